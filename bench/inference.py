#!/usr/bin/env python3
"""Inference of one chunk at batch 1, side by side in one run (issue 14): this CPU's matmul peaks, `wog bench
--breakdown` (wog's chunk by part), the plain-PyTorch reference by part with its FLOPs, the same reference
exported to ONNX and run by onnxruntime, and `wog serve` round trips (1, 8 and 32 clients, batching off and on)
on a checkpoint of the preset. Writes bench/results/inference.md (and the raw JSON beside it).

    .venv/bin/python bench/inference.py --model configs/models/metaworld-fast.toml \\
        --checkpoint RUN_DIR [--rounds 5] [--reps 10] [--threads 1,2]

Run it with nothing else on the machine: every number here is a time. Needs the project venv (torch, onnx,
onnxruntime, onnxscript) and a built `wog` + `wog-serve-bench` (`cargo build -p wog-cli -p wog-serve`).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent


def sh(cmd, env=None) -> str:
    return subprocess.run(cmd, check=True, capture_output=True, text=True, env=env, cwd=ROOT).stdout


def machine() -> str:
    model = next((ln.split(":", 1)[1].strip() for ln in sh(["lscpu"]).splitlines() if ln.startswith("Model name")), "?")
    flags = set(Path("/proc/cpuinfo").read_text().split())
    feats = [f for f in ("avx2", "fma", "avx512f", "avx512_bf16", "amx_bf16") if f in flags]
    return f"{model}, {os.cpu_count()} cores, flags {' '.join(feats)}"


def matmul_peaks(threads: list[int]) -> dict[str, float]:
    """GFLOP/s of torch.mm (the libtorch `wog` links) on square f32 matrices, and bf16 at the most threads."""
    def rate(n, dtype, reps):
        a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
        a @ b
        ts = []
        for _ in range(reps):
            t = time.perf_counter()
            a @ b
            ts.append(time.perf_counter() - t)
        return 2 * n**3 / statistics.median(ts) / 1e9

    out = {}
    for th in threads:
        torch.set_num_threads(th)
        out[f"f32, {th} thread(s)"] = max(rate(1024, torch.float32, 20), rate(2048, torch.float32, 5))
    out[f"bf16, {max(threads)} thread(s)"] = rate(512, torch.bfloat16, 5)
    return out


def wog_breakdown(wog: str, model: str, reps: int, threads: int, checkpoint: str | None,
                  dtype: str = "f32") -> dict[str, float]:
    with tempfile.NamedTemporaryFile(suffix=".json") as f:
        env = dict(os.environ, OMP_NUM_THREADS=str(threads))
        extra = ["--checkpoint", checkpoint] if checkpoint else []
        sh([wog, "bench", "--model", model, "--breakdown", "--dtypes", dtype, "--steps", str(reps), "--json", f.name]
           + extra, env)
        return json.loads(Path(f.name).read_text())["parts"][dtype]


def torch_int8(ref):
    """PyTorch's own int8 for the same scope as `wog --dtype int8`: a copy of the reference whose vision towers'
    nn.Linear layers are dynamically quantised (torch.ao quantize_dynamic, fbgemm, per-tensor qint8 weights)."""
    import copy
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        q = copy.deepcopy(ref)
        q.vision = torch.ao.quantization.quantize_dynamic(q.vision, {torch.nn.Linear}, dtype=torch.qint8)
    return q


def ort_int8(path: str, inputs, threads: int):
    """onnxruntime's dynamic int8 quantisation (`quantize_dynamic`, QInt8 weights, every MatMul with a constant
    weight: what a user deploying the exported chunk would run) of the exported f32 chunk at `path`, after
    onnxruntime's own pre-processing (shape inference; without it the quantised Gemm nodes do not load)."""
    import onnxruntime as ort
    from onnxruntime.quantization import QuantType, quantize_dynamic
    from onnxruntime.quantization.shape_inference import quant_pre_process

    pre, qpath = path.replace(".onnx", ".pre.onnx"), path.replace(".onnx", ".int8.onnx")
    quant_pre_process(path, pre)
    quantize_dynamic(pre, qpath, weight_type=QuantType.QInt8)
    so = ort.SessionOptions()
    so.intra_op_num_threads, so.inter_op_num_threads = threads, 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    sess = ort.InferenceSession(qpath, so, providers=["CPUExecutionProvider"])
    feed = {i.name: t.numpy() for i, t in zip(sess.get_inputs(), inputs)}
    return lambda: sess.run(None, feed)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """`wog serve` on a checkpoint with `threads` libtorch threads and --max-batch, on a free port."""

    def __init__(self, wog: str, checkpoint: str, threads: int, max_batch: int, dtype: str = "auto"):
        self.port = free_port()
        env = dict(os.environ, OMP_NUM_THREADS=str(threads))
        self.log = tempfile.NamedTemporaryFile(suffix=".serve.log")
        self.proc = subprocess.Popen([wog, "serve", "--checkpoint", checkpoint, "--port", str(self.port),
                                      "--max-batch", str(max_batch), "--dtype", dtype], env=env,
                                     stdout=subprocess.DEVNULL, stderr=self.log, cwd=ROOT)
        for _ in range(600):
            try:
                socket.create_connection(("127.0.0.1", self.port), 0.2).close()
                return
            except OSError:
                if self.proc.poll() is not None:
                    break
                time.sleep(0.1)
        tail = Path(self.log.name).read_text(errors="replace")[-2000:]
        raise RuntimeError(f"wog serve --dtype {dtype} never opened its port:\n{tail}")

    def dtype_line(self) -> str:
        """The server log's `dtype auto: ...` line (which dtype `--dtype auto` chose, and why), or ''."""
        log = Path(self.log.name).read_text(errors="replace")
        return next((l[l.index("dtype auto:"):].strip() for l in log.splitlines() if "dtype auto:" in l), "")

    def load(self, loadgen: str, clients: int, requests: int, size: int = 128) -> dict:
        out = sh([loadgen, "load", "--url", f"ws://127.0.0.1:{self.port}", "--clients", str(clients), "--requests",
                  str(requests), "--warmup", "3", "--size", str(size)])
        return json.loads(out.strip().splitlines()[-1])

    def close(self):
        self.proc.kill()
        self.proc.wait()
        self.log.close()


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", default="configs/models/metaworld-fast.toml")
    ap.add_argument("--checkpoint", help="a trained run of --model: wog's rows and the serving rows use it (omitted: "
                                         "random weights, no serving rows)")
    ap.add_argument("--rounds", type=int, default=5, help="rounds of wog, PyTorch, onnxruntime (and serve) in turn")
    ap.add_argument("--reps", type=int, default=10, help="timed calls of each part per round")
    ap.add_argument("--requests", type=int, default=20, help="requests of the 1-client serving round")
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--int8", action="store_true", help="also time `wog --dtype int8` (the checkpoint calibrated by "
                                                          "`wog quantize`) beside PyTorch's and onnxruntime's dynamic int8")
    ap.add_argument("--out", default="bench/results/inference.md")
    ap.add_argument("--wog", default=os.environ.get("WOG_BIN", str(ROOT / "target/debug/wog")))
    ap.add_argument("--loadgen", default=os.environ.get("WOG_SERVE_BENCH_BIN",
                                                        str(ROOT / "target/debug/wog-serve-bench")))
    ap.add_argument("--render", action="store_true", help="only rewrite --out from its .json (after a change of "
                                                            "the report's layout; no timing)")
    a = ap.parse_args()
    if a.render:
        out = ROOT / a.out
        raw = json.loads(out.with_suffix(".json").read_text())
        keep = out.read_text().partition("\n## Reading")[1:] if out.exists() else ("", "")
        out.write_text(report(raw, argparse.Namespace(**raw["args"])) + "".join(keep))
        return
    if a.int8 and not a.checkpoint:
        ap.error("--int8 needs --checkpoint (a run calibrated by `wog quantize`)")
    sys.path.insert(0, str(ROOT / "bench"))
    import tomllib

    import torch_reference as tr

    threads = [int(t) for t in a.threads.split(",")]
    started = datetime.datetime.now(datetime.timezone.utc)
    raw = {"machine": machine(), "commit": sh(["git", "rev-parse", "--short", "HEAD"]).strip(),
           "started": started.isoformat(timespec="minutes"), "loadavg_before": os.getloadavg()[0],
           "args": vars(a), "torch": torch.__version__}
    raw["peaks_gflops"] = matmul_peaks(threads)
    print(raw, file=sys.stderr)
    cfg = tomllib.loads((ROOT / a.model).read_text())
    torch.manual_seed(0)
    ref = tr.Policy(cfg)
    raw["threads"] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for th in threads:
            torch.set_num_threads(th)
            _, flops, inputs = tr.breakdown(ref, cfg, 1, 1)
            run_ort, diff = tr.onnx_session(ref, inputs, os.path.join(tmp, f"chunk{th}.onnx"), th)
            import onnxruntime

            cell = {"flops": flops, "onnx_max_abs_diff": diff, "onnxruntime": onnxruntime.__version__, "rounds": []}
            servers = {}
            try:
                # Started inside the try: a server that fails to start must not leave the others running.
                # The f32 rows serve in f32, as `wog bench --dtypes f32` times; `auto` beside them, with the
                # dtype its start-up chunk probe chose (the default a user gets).
                for mb in (1, 8) if a.checkpoint else ():
                    servers[mb] = Server(a.wog, a.checkpoint, th, mb, "f32")
                if a.checkpoint:
                    servers["auto"] = Server(a.wog, a.checkpoint, th, 1, "auto")
                    cell["auto_choice"] = servers["auto"].dtype_line()
                if a.int8:
                    ref_q, run_ort_q = torch_int8(ref), ort_int8(os.path.join(tmp, f"chunk{th}.onnx"), inputs, th)
                    servers["int8"] = Server(a.wog, a.checkpoint, th, 1, "int8")
                for r in range(a.rounds):
                    # Each engine's idle worker threads (libgomp's, onnxruntime's) spin for a while after work: a
                    # pause between the phases keeps one from taking the cores of the next.
                    rnd = {}
                    if servers:
                        # The served chunk is timed on both sides of `wog bench`'s (serve, bench, serve): the VM's
                        # speed drifts within a round, and the mean of the two brackets cancels a steady drift.
                        rnd["serve_1_before"] = servers[1].load(a.loadgen, 1, a.requests)
                        time.sleep(1)
                    rnd["wog"] = wog_breakdown(a.wog, a.model, a.reps, th, a.checkpoint)
                    if servers:
                        time.sleep(1)
                        rnd["serve_1"] = servers[1].load(a.loadgen, 1, a.requests)
                        time.sleep(1)
                        rnd["serve_auto"] = servers["auto"].load(a.loadgen, 1, a.requests)
                    time.sleep(1)
                    torch.set_num_threads(th)
                    rnd["torch"] = tr.breakdown(ref, cfg, 2, a.reps)[0]
                    time.sleep(1)
                    rnd["onnxruntime_ms"] = tr.median_ms(run_ort, 2, a.reps, [])
                    time.sleep(1)
                    if a.int8:
                        rnd["wog_int8"] = wog_breakdown(a.wog, a.model, a.reps, th, a.checkpoint, "int8")
                        time.sleep(1)
                        rnd["serve_int8"] = servers["int8"].load(a.loadgen, 1, a.requests)
                        time.sleep(1)
                        torch.set_num_threads(th)
                        rnd["torch_int8_ms"] = tr.median_ms(lambda: ref_q.act(*inputs), 2, a.reps, [])
                        time.sleep(1)
                        rnd["onnxruntime_int8_ms"] = tr.median_ms(run_ort_q, 2, a.reps, [])
                        time.sleep(1)
                    print(th, r, rnd["wog"]["whole chunk (TrainedPolicy::act)"], rnd["torch"]["whole chunk (act)"],
                          rnd["onnxruntime_ms"], rnd.get("serve_1", {}).get("p50_ms"), file=sys.stderr)
                    cell["rounds"].append(rnd)
                cell["serve"] = [dict(max_batch=mb, **s.load(a.loadgen, c, n)) for mb, s in servers.items()
                                 if mb not in ("int8", "auto") for c, n in ((1, a.requests), (8, max(4, a.requests // 2)), (32, max(2, a.requests // 5)))]
            finally:
                for s in servers.values():
                    s.close()
            raw["threads"][th] = cell
    raw["loadavg_after"] = os.getloadavg()[0]
    out = ROOT / a.out
    out.with_suffix(".json").write_text(json.dumps(raw, indent=1))
    # A hand-written "## Reading" section of the previous file is kept (its numbers are then to be checked).
    keep = out.read_text().partition("\n## Reading")[1:] if out.exists() else ("", "")
    out.write_text(report(raw, a) + "".join(keep))
    print(f"wrote {out} and {out.with_suffix('.json')}", file=sys.stderr)


def med(xs):
    return statistics.median(xs)


def spread(xs):
    return f"{med(xs):.2f} ({min(xs):.2f}–{max(xs):.2f})"


def report(raw: dict, a) -> str:
    peaks = raw["peaks_gflops"]
    bracketed = any("serve_1_before" in r for c in raw["threads"].values() for r in c["rounds"])
    profile = ("release profile" if Path(raw["args"]["wog"]).parent.name == "release"
               else "dev profile, dependencies at opt-level 3")
    md = ["# Inference: one chunk at batch 1, wog beside PyTorch and onnxruntime (issue 14)\n",
          f"- Machine: {raw['machine']}; no GPU. Date {raw['started']} UTC, commit {raw['commit']} (`wog` {profile}), "
          f"torch {raw['torch']}. Load average {raw['loadavg_before']:.2f} before, "
          f"{raw['loadavg_after']:.2f} after (nothing else running).",
          f"- Command: `.venv/bin/python bench/inference.py --model {a.model} --checkpoint <a trained run of it> "
          f"--rounds {a.rounds} --reps {a.reps} --threads {a.threads}{' --int8' if a.int8 else ''} --wog {a.wog} "
          f"--loadgen {a.loadgen}`; raw numbers in "
          f"`{Path(a.out).with_suffix('.json').name}`.",
          f"- {a.rounds} rounds, each timing "
          + ("one `wog serve` client, wog, the client again, " if bracketed else "wog, one `wog serve` client, ")
          + "PyTorch and onnxruntime in turn (1 s apart), "
          f"{a.reps} calls per part a round after 2 warm-ups: this VM's speed drifts by tens of percent from minute "
          "to minute, so ratios are taken within a round and reported as the median (min–max) over rounds. f32, "
          "batch 1. wog acts with the trained checkpoint; PyTorch = `bench/torch_reference.py` (eager, the same "
          "architecture, random weights of the same shapes: the times do not depend on the values); onnxruntime = "
          "that reference's whole chunk exported by `torch.onnx.export(dynamo=True)` (Euler loop unrolled), CPU "
          "provider, all graph optimisations, as many intra-op threads as libtorch.",
          "- Matmul peaks measured in the same run (torch.mm, square f32 1024/2048, the better; bf16 512): " +
          ", ".join(f"{k} **{v:.0f} GFLOP/s**" for k, v in peaks.items()) + ".\n"]
    for th, cell in raw["threads"].items():
        rounds, flops = cell["rounds"], cell["flops"]
        peak = peaks[f"f32, {th} thread(s)"]
        W = lambda k: [r["wog"][k] for r in rounds]  # noqa: E731
        T = lambda k: [r["torch"][k] for r in rounds]  # noqa: E731
        steps = [k for k in rounds[0]["wog"] if k.startswith("DiT Euler step")]
        w_dit = [sum(r["wog"][k] for k in steps) for r in rounds]
        t_dit = [sum(r["torch"][k] for k in steps) for r in rounds]
        w_noplan = W([k for k in rounds[0]["wog"] if "without the plan" in k][0])
        acting = [k for k in rounds[0]["wog"] if "as acting integrates" in k]
        f_dit = sum(flops[k] for k in steps)
        rows = [("vision tower", W("vision tower"), T("vision tower"), flops["vision tower"]),
                ("projector + LM", W("projector + LM"), T("projector + LM"), flops["projector + LM"]),
                ("condition embedding", W("condition embedding"), T("condition embedding"), flops["condition embedding"]),
                ("DiT plan, once a chunk (wog only)", W("DiT plan (once a chunk)"), None, None),
                (f"DiT, {len(steps)} Euler steps (wog: planned)", w_dit, t_dit, f_dit),
                (f"DiT, {len(steps)} Euler steps through `velocity` (no plan)", w_noplan, t_dit, f_dit)]
        if acting:  # the native head (f32 on the CPU), its once-a-chunk part included
            rows.append((f"DiT, {len(steps)} Euler steps as wog acts (native head, plan included)", W(acting[0]),
                         t_dit, f_dit))
        rows.append(("whole chunk", W("whole chunk (TrainedPolicy::act)"), T("whole chunk (act)"),
                     flops["whole chunk (act)"]))
        md.append(f"\n## {th} thread(s)\n")
        md.append("| part | MFLOP | wog (ms) | wog GFLOP/s (% of f32 peak) | PyTorch (ms) | wog / PyTorch |")
        md.append("|---|---|---|---|---|---|")
        for name, w, t, fl in rows:
            line = f"| {name} | {fl / 1e6:.1f} |" if fl is not None else f"| {name} | |"
            line += f" {spread(w)} |"
            line += f" {fl / med(w) / 1e6:.1f} ({100 * fl / med(w) / 1e6 / peak:.0f} %) |" if fl else " |"
            line += f" {spread(t)} | {spread([x / y for x, y in zip(w, t)])} |" if t else " | |"
            md.append(line)
        whole = W("whole chunk (TrainedPolicy::act)")
        ort = [r["onnxruntime_ms"] for r in rounds]
        md.append(f"\nonnxruntime {cell['onnxruntime']}, whole chunk: **{spread(ort)} ms** (max |onnxruntime − PyTorch| "
                  f"= {cell['onnx_max_abs_diff']:.1e}). Per round: wog / onnxruntime **{spread([w / o for w, o in zip(whole, ort)])}**, "
                  f"wog / PyTorch **{spread([w / t for w, t in zip(whole, T('whole chunk (act)'))])}**.")
        if "serve_1" in rounds[0]:
            # Rounds of the serve-bench-serve order: a round's served p50 is the mean of the two around the bench.
            both = lambda r, k: ((r["serve_1_before"][k] + r["serve_1"][k]) / 2 if "serve_1_before" in r  # noqa: E731
                                 else r["serve_1"][k])
            s1 = [both(r, "p50_ms") for r in rounds]
            pol = [both(r, "policy_p50_ms") for r in rounds]
            order = (f"{a.requests} requests before and {a.requests} after `wog bench` each round (their mean)"
                     if bracketed else f"{a.requests} requests a round, after `wog bench`")
            md.append(f"\n`wog serve --dtype f32` (max_batch 1), 1 client, {order}: p50 round trip "
                      f"**{spread(s1)} ms**, of which the server's forward pass {spread(pol)} ms; per round, serve p50 / "
                      f"`wog bench` whole chunk = **{spread([s / w for s, w in zip(s1, whole)])}**.")
            if "serve_auto" in rounds[0]:
                sa = [r["serve_auto"]["p50_ms"] for r in rounds]
                md.append(f"\n`wog serve --dtype auto` (the default), 1 client: {cell.get('auto_choice') or 'no choice logged'}; "
                          f"p50 round trip **{spread(sa)} ms**, per round / the f32 server's "
                          f"{spread([x / y for x, y in zip(sa, s1)])}.")
            md.append("\n| max_batch | clients | requests | p50 (ms) | p99 (ms) | throughput (req/s) | server forward p50 (ms) |")
            md.append("|---|---|---|---|---|---|---|")
            for r in cell["serve"]:
                md.append(f"| {r['max_batch']} | {r['clients']} | {r['requests']} | {r['p50_ms']:.1f} | {r['p99_ms']:.1f} "
                          f"| {r['throughput_rps']:.1f} | {r['policy_p50_ms']:.1f} |")
        if "wog_int8" in rounds[0]:
            md.append(int8_report(rounds, flops, peak, whole, ort, T("whole chunk (act)")))
    return "\n".join(md) + "\n"


def int8_report(rounds, flops, peak, whole, ort, torch_f32) -> str:
    """The int8 rows of one thread count: wog's int8 chunk by part and whole, beside the f32 peers of the same
    rounds and PyTorch's and onnxruntime's own dynamic int8."""
    q = lambda k: [r["wog_int8"][k] for r in rounds]  # noqa: E731
    qw, tq, oq = q("whole chunk (TrainedPolicy::act)"), [r["torch_int8_ms"] for r in rounds], \
        [r["onnxruntime_int8_ms"] for r in rounds]
    tower = q("vision tower")
    steps = [k for k in rounds[0]["wog_int8"] if k.startswith("DiT Euler step")]
    acting = [k for k in rounds[0]["wog_int8"] if "as acting integrates" in k]
    dit = [r["wog_int8"][acting[0]] for r in rounds] if acting else \
        [sum(r["wog_int8"][k] for k in steps) + r["wog_int8"]["DiT plan (once a chunk)"] for r in rounds]
    s1 = [r["serve_int8"]["p50_ms"] for r in rounds]
    ratio = lambda a, b: spread([x / y for x, y in zip(a, b)])  # noqa: E731
    md = ["\n### int8 (`--dtype int8`: the vision tower's linear layers in int8, fbgemm; everything else f32)\n",
          "| | ms | wog int8 / it |", "|---|---|---|",
          f"| **wog int8, whole chunk** | **{spread(qw)}** | |",
          f"| wog int8, vision tower ({flops['vision tower'] / 1e6:.0f} MFLOP: "
          f"{flops['vision tower'] / med(tower) / 1e6:.0f} GFLOP/s, {100 * flops['vision tower'] / med(tower) / 1e6 / peak:.0f} % "
          f"of the f32 peak) | {spread(tower)} | |",
          f"| wog int8, DiT, {len(steps)} Euler steps as it acts"
          f"{' (native head, plan included)' if acting else ' (plan + steps)'} | {spread(dit)} | |",
          f"| wog f32, whole chunk | {spread(whole)} | {ratio(qw, whole)} |",
          f"| PyTorch f32 | {spread(torch_f32)} | {ratio(qw, torch_f32)} |",
          f"| PyTorch, vision tower dynamic int8 (`quantize_dynamic`) | {spread(tq)} | {ratio(qw, tq)} |",
          f"| onnxruntime f32 | {spread(ort)} | {ratio(qw, ort)} |",
          f"| onnxruntime dynamic int8 (`quantize_dynamic`, every MatMul) | {spread(oq)} | {ratio(qw, oq)} |",
          f"| `wog serve --dtype int8`, 1 client, p50 round trip | {spread(s1)} | {ratio(qw, s1)} |",
          f"| … of which the server's forward pass | {spread([r['serve_int8']['policy_p50_ms'] for r in rounds])} | |"]
    return "\n".join(md)


if __name__ == "__main__":
    main()
