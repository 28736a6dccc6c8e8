#!/usr/bin/env python3
"""Step time of the real data-parallel `wog train` at 1 and 2 ranks and the same global batch.

Runs `wog launch --nproc N -- train --config configs/train/stage1.toml …` (tiny preset, synthetic data) for
each configuration, reads rank 0's metrics.jsonl and prints a Markdown table of medians (first WARMUP steps
dropped). Usage, from the repo root after `cargo build -p wog-cli`:

    python3 crates/wog-dist/scripts/bench_train.py [--wog target/debug/wog] [--steps 40] [--global-batch 16]
"""
import argparse
import json
import os
import statistics
import subprocess
import tempfile

WARMUP = 5


def run(wog, nproc, threads, batch, steps, extra):
    out = tempfile.mkdtemp(prefix=f"wog-bench-dist-{nproc}-")
    sets = [
        f"run.steps={steps}", f"run.out_dir={out}", "run.eval_every=0", "run.save_every=0",
        f"run.threads={threads}", f"batch.size={batch}", *extra,
    ]
    cmd = [wog, "launch", "--nproc", str(nproc), "--", "train", "--config", "configs/train/stage1.toml"]
    for s in sets:
        cmd += ["--set", s]
    env = dict(os.environ, WOG_NO_PROGRESS="1", OMP_NUM_THREADS=str(threads), WOG_LOG="warn")
    subprocess.run(cmd, check=True, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    rows = [json.loads(l) for l in open(os.path.join(out, "metrics.jsonl"))]
    rows = [r for r in rows if "step_s" in r][WARMUP:]
    med = lambda k: statistics.median(r.get(k, 0.0) for r in rows) * 1e3
    return {k: med(k) for k in ["step_s", "data_s", "forward_s", "backward_s", "all_reduce_s", "optim_s"]}, rows[-1]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--wog", default=os.path.join(os.environ.get("CARGO_TARGET_DIR", "target"), "debug", "wog"))
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--global-batch", type=int, default=16)
    a = ap.parse_args()
    cores = os.cpu_count() or 1
    gb = a.global_batch
    configs = [
        ("1", 1, cores, gb, []),
        ("1", 1, 1, gb, []),
        ("2", 2, max(1, cores // 2), gb // 2, []),
        ("2, ZeRO-1", 2, max(1, cores // 2), gb // 2, ["batch.zero1=true"]),
    ]
    load = open("/proc/loadavg").read().split()[0]
    print(f"load average at start: {load}; {a.steps} steps, medians of steps {WARMUP + 1}..{a.steps}\n")
    print("| ranks | threads / rank | per-rank batch | step (ms) | data | forward | backward | grad all-reduce | "
          "optimizer | samples/s |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for label, n, t, b, extra in configs:
        m, last = run(a.wog, n, t, b, a.steps, extra)
        print(f"| {label} | {t} | {b} | {m['step_s']:.1f} | {m['data_s']:.1f} | {m['forward_s']:.1f} | "
              f"{m['backward_s']:.1f} | {m['all_reduce_s']:.1f} | {m['optim_s']:.1f} | "
              f"{gb / (m['step_s'] / 1e3):.0f} |", flush=True)


if __name__ == "__main__":
    main()
