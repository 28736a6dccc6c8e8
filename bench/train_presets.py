#!/usr/bin/env python3
"""Training benchmark of every preset at the CPU (tiny) size, f32 and bf16.

Each (preset, dtype) is one fresh `wog train` process: its peak memory is that process's max RSS
(os.wait4), and its per-step times are the medians of the trainer's own metrics.jsonl columns
(data_s, forward_s, backward_s, optim_s, step_s, samples_per_s) after `--warmup` steps.
Stage-II presets start from the stage-I run of the same encoder set and dtype made earlier in the same
invocation. Human-data presets read the repo's LeRobot fixture for every dataset of their mixture.

    python3 bench/train_presets.py --wog target/debug/wog --out bench/results/train.md
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
TRAIN = REPO / "configs" / "train"

# (label, preset parents, stage-I label to init from)
PRESETS = [
    ("stage1", ["stage1.toml"], None),
    ("stage2", ["stage2.toml"], "stage1"),
    ("finetune", ["finetune.toml"], "stage2"),
    ("vanilla", ["vanilla.toml"], None),
    ("no-cotrain", ["no-cotrain.toml"], "stage1"),
    ("no-future-encoder", ["no-future-encoder.toml"], None),
    ("no-future-encoder-stage2", ["no-future-encoder-stage2.toml"], "stage1"),
    ("stage1 + dino-siglip", ["stage1.toml", "encoders/dino-siglip.toml"], None),
    ("stage2 + dino-siglip", ["stage2.toml", "encoders/dino-siglip.toml"], "stage1 + dino-siglip"),
    ("stage1 + dino-vae", ["stage1.toml", "encoders/dino-vae.toml"], None),
    ("stage2 + dino-vae", ["stage2.toml", "encoders/dino-vae.toml"], "stage1 + dino-vae"),
    ("human/va-stage1", ["human/va-stage1.toml"], None),
    ("human/va-stage2", ["human/va-stage2.toml"], "human/va-stage1"),
    ("human/v-stage1", ["human/v-stage1.toml"], None),
    ("human/v-stage2", ["human/v-stage2.toml"], "human/v-stage1"),
]
# The Meta-World CPU preset (frozen DINOv2-S features from the cache, batch 32 as the preset says), with --metaworld DATA.
METAWORLD = [
    ("metaworld/wog-stage1", ["metaworld/wog-stage1.toml"], None),
    ("metaworld/wog-stage2", ["metaworld/wog-stage2.toml"], "metaworld/wog-stage1"),
    ("metaworld/no-cotrain", ["metaworld/no-cotrain.toml"], "metaworld/wog-stage1"),
    ("metaworld/vanilla", ["metaworld/vanilla.toml"], None),
]
# Issue 12: the same four variants on the earlier Meta-World preset (issue 7's model, batch 32, 300-step recipe),
# measured in the same run as the fast preset that is now the default: `metaworld-v1/*` rows.
V1_SETS = ['model="configs/models/metaworld-cpu.toml"', "batch.size=32"]
METAWORLD_V1 = [(label.replace("metaworld/", "metaworld-v1/"), parents,
                 init.replace("metaworld/", "metaworld-v1/") if init else None) for label, parents, init in METAWORLD]
# Issue 12, fourth session: the fast preset as it was before its DiT took 4 steps a token and its LM 2 layers
# (`metaworld-f1/*` rows), in the same run as the current one.
F1_PATCH = {"head.action_patch": 1, "vlm.lm.num_layers": 4}
F1_SETS = [f"model_patch.{key}={value}" for key, value in F1_PATCH.items()]
METAWORLD_F1 = [(label.replace("metaworld/", "metaworld-f1/"), parents,
                 init.replace("metaworld/", "metaworld-f1/") if init else None) for label, parents, init in METAWORLD]
MIXTURES = ["oxe_wog", "oxe_wog_human", "oxe_wog_human_annotated", "oxe_wog_human_va"]


def fixture_root(work: Path) -> Path:
    """Every dataset path of the human-data mixtures -> the LeRobot fixture (symlinks)."""
    import tomllib

    root = work / "oxe"
    root.mkdir(parents=True, exist_ok=True)
    for m in MIXTURES:
        mix = tomllib.loads((REPO / "configs" / "mixtures" / f"{m}.toml").read_text())
        for d in mix["datasets"]:
            link = root / d["path"]
            if not link.exists():
                link.symlink_to(REPO / "fixtures" / "lerobot" / "v30_png")
    return root


def run_one(args, work: Path, label: str, parents, init: Path | None, dtype: str, data_root: Path):
    slug = label.replace(" + ", "-").replace("/", "-") + "-" + dtype
    cfg = work / f"{slug}.toml"
    cfg.write_text("extends = [%s]\n" % ", ".join(json.dumps(str(TRAIN / p)) for p in parents))
    out = work / slug
    sets = [
        f"run.steps={args.steps}",
        f'run.out_dir="{out}"',
        f'run.dtype="{dtype}"',
        "run.save_every=0",
        "run.eval_every=0",
        "run.log_every=1",
        f"run.threads={args.threads}",
    ]
    if label.startswith("metaworld"):
        sets.append(f'data.dataset="{args.metaworld}"')  # the preset's own batch (32)
    else:
        sets.append(f"batch.size={args.batch}")
    if label.startswith("metaworld-v1/"):
        sets += V1_SETS
    if label.startswith("metaworld-f1/"):
        sets += F1_SETS
    if init is not None:
        sets.append(f'run.init_from="{init}"')
    if label.startswith("human/"):
        sets += [f'data.data_root="{data_root}"', "model_patch.head.action_dim=4", "data.loader.workers=1"]
    cmd = [args.wog, "train", "--config", str(cfg)] + [x for s in sets for x in ("--set", s)]
    env = dict(os.environ, WOG_NO_PROGRESS="1", WOG_LOG="warn")
    t0 = time.time()
    p = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, ru = os.wait4(p.pid, 0)
    err = p.stderr.read().decode(errors="replace")
    wall = time.time() - t0
    if status != 0:
        sys.exit(f"{label} {dtype}: wog train failed:\n{err[-2000:]}")
    rows = [json.loads(l) for l in (out / "metrics.jsonl").read_text().splitlines() if l.strip()]
    rows = [r for r in rows if "data_s" in r][args.warmup :]
    med = lambda k: statistics.median(r[k] for r in rows)
    return out, {
        "preset": label,
        "dtype": dtype,
        "samples_per_s": med("samples_per_s"),
        "step_ms": 1e3 * med("step_s"),
        "data_ms": 1e3 * med("data_s"),
        "forward_ms": 1e3 * med("forward_s"),
        "backward_ms": 1e3 * med("backward_s"),
        "optim_ms": 1e3 * med("optim_s"),
        "max_rss_mib": ru.ru_maxrss / 1024.0,
        "wall_s": wall,
        "final_loss": rows[-1]["loss"],
    }


def matmul_peak(python: str, threads: int) -> dict[str, float]:
    """torch's f32 and bf16 square-matmul GFLOP/s (best of n = 256, 512, 1024) at `threads`, in a child process
    of the same run, so the achieved fraction below is against this CPU's own peak."""
    code = f"""
import json, time, torch
torch.set_num_threads({threads})
out = {{}}
for kind in (torch.float32, torch.bfloat16):
    best = 0.0
    for n in (256, 512, 1024):
        a, b = torch.randn(n, n, dtype=kind), torch.randn(n, n, dtype=kind)
        for _ in range(2): a @ b
        t, k = time.perf_counter(), 0
        while time.perf_counter() - t < 0.5 or k < 2:
            a @ b; k += 1
        best = max(best, 2 * n ** 3 * k / (time.perf_counter() - t) / 1e9)
    out[str(kind).split(".")[1]] = best
print(json.dumps(out))
"""
    r = subprocess.run([python, "-c", code], capture_output=True, text=True, check=True)
    return json.loads(r.stdout.strip().splitlines()[-1])


def model_flops(label: str) -> float | None:
    """Training FLOPs per sample of a Meta-World row (bench/flops.py), None for the tiny rows."""
    if not label.startswith("metaworld"):
        return None
    sys.path.insert(0, str(REPO / "bench"))
    import flops

    model = "metaworld-cpu.toml" if label.startswith("metaworld-v1/") else "metaworld-fast.toml"
    cfg = flops.load(str(REPO / "configs" / "models" / model))
    if label.startswith("metaworld-f1/"):
        for key, value in F1_PATCH.items():
            *path, leaf = key.split(".")
            table = cfg
            for k in path:
                table = table[k]
            table[leaf] = value
    return flops.train_flops(cfg, label.split("/", 1)[1])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--wog", default=str(REPO / "target" / "debug" / "wog"))
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--dtypes", default="f32,bf16")
    ap.add_argument("--only", default="", help="comma-separated preset labels (default: all)")
    ap.add_argument("--work", default="/tmp/wog-bench-train")
    ap.add_argument("--out", default="")
    ap.add_argument("--json", default="")
    ap.add_argument("--metaworld", default="", help="a Meta-World LeRobot dataset with its feature cache: adds the CPU preset's rows")
    ap.add_argument("--python", default=str(REPO / ".venv" / "bin" / "python"), help="python with torch, for the matmul peak")
    args = ap.parse_args()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    data_root = fixture_root(work)
    only = set(filter(None, args.only.split(",")))
    results = []
    for dtype in args.dtypes.split(","):
        runs = {}
        for label, parents, init in PRESETS + (METAWORLD_V1 + METAWORLD_F1 + METAWORLD if args.metaworld else []):
            if only and label not in only:
                continue
            init_dir = runs.get(init) if init else None
            if init and init_dir is None:
                print(f"skip {label}: {init} did not run", file=sys.stderr)
                continue
            out, r = run_one(args, work, label, parents, init_dir, dtype, data_root)
            runs[label] = out
            results.append(r)
            print(json.dumps(r), flush=True)
    head = (
        f"`python3 bench/train_presets.py --steps {args.steps} --warmup {args.warmup} --batch {args.batch} "
        f"--threads {args.threads}" + (f" --metaworld {args.metaworld}" if args.metaworld else "")
        + f"` (tiny model at 32 px and batch {args.batch}; `metaworld/*` rows: the fast Meta-World preset "
        f"(metaworld-fast.toml), `metaworld-f1/*` it before its DiT took 4 steps a token and its LM 2 layers, "
        f"`metaworld-v1/*` the earlier one (metaworld-cpu.toml), 128 px, DINOv2-S features from "
        f"the cache, batch 32; medians of steps {args.warmup + 1}-{args.steps}; "
        "one fresh `wog train` process per row)\n\n"
        "| preset | dtype | samples/s | step (ms) | data (ms) | forward (ms) | backward (ms) | optimizer (ms) | peak RSS (MiB) |\n"
        "|---|---|---|---|---|---|---|---|---|\n"
    )
    body = "".join(
        f"| {r['preset']} | {r['dtype']} | {r['samples_per_s']:.1f} | {r['step_ms']:.0f} | {r['data_ms']:.1f} | "
        f"{r['forward_ms']:.0f} | {r['backward_ms']:.0f} | {r['optim_ms']:.1f} | {r['max_rss_mib']:.0f} |\n"
        for r in results
    )
    mw = [r for r in results if r["preset"].startswith("metaworld")]
    if mw:
        peak = matmul_peak(args.python, args.threads)
        body += (f"\nModel FLOPs per training sample (bench/flops.py) and the achieved fraction of this CPU's torch matmul "
                 f"peak measured in the same run ({args.threads} threads: f32 {peak['float32']:.0f} GFLOP/s, bf16 "
                 f"{peak['bfloat16']:.0f} GFLOP/s):\n\n| preset | dtype | MFLOP / sample | GFLOP/s achieved | % of peak | "
                 "samples/s vs metaworld-v1 |\n|---|---|---|---|---|---|\n")
        for r in mw:
            f = model_flops(r["preset"])
            achieved = f * r["samples_per_s"] / 1e9
            pk = peak["float32" if r["dtype"] == "f32" else "bfloat16"]
            base = next((b for b in mw if b["dtype"] == r["dtype"]
                         and b["preset"] == "metaworld-v1/" + r["preset"].split("/", 1)[1]), None)
            ratio = f"{r['samples_per_s'] / base['samples_per_s']:.2f}x" if base and base is not r else "-"
            body += (f"| {r['preset']} | {r['dtype']} | {f / 1e6:.0f} | {achieved:.1f} | {100 * achieved / pk:.0f} % | "
                     f"{ratio} |\n")
    print(head + body)
    if args.out:
        with open(args.out, "a") as f:
            f.write("\n" + head + body)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
