#!/usr/bin/env python
"""Learning curves of Meta-World runs (issue 12): for every saved checkpoint of each run, the held-out flow loss
(from z, and with the true future conditions O^c: stage I's upper bound) on demos of the evaluation layouts, and
closed-loop success on held-out layouts; plus the training loss. The step counts of the presets are chosen where
these flatten.

    MUJOCO_GL=egl .venvs/sim/bin/python sim/metaworld/curves.py --run vanilla=runs/van --run wog-stage1=runs/s1 \\
        --offline-data /work/data/mw10x4-eval --eval-episodes 3 --out results/curves

Runs need `run.save_every` checkpoints (`step-*`); each checkpoint's numbers are cached beside it
(`offline.json`, `eval-N/`), so an interrupted call continues. A run started from another (`run.init_from`: stage
II from stage I) is drawn at total optimizer steps; a run named `*stage1*` gets no closed loop (it acts from the true
future, which a deployed policy does not see). The closed loop shows the policy the held-out demos' camera view and
image size (`--offline-data`, recorded as the training data were). Writes <out>/curves.json and <out>/curves.png.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tomllib
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_sim  # noqa: E402
import simlib  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


def checkpoints(run: Path) -> list[tuple[int, Path]]:
    out = []
    for p in sorted((run / "checkpoints").glob("step-*")):
        if p.is_dir() and (p / "model.safetensors").exists():
            out.append((int(p.name.split("-")[1]), p))
    return out


def steps_before(run: Path) -> int:
    """Optimizer steps the run's weights had taken before it started: a stage II run (`run.init_from` in its
    resolved config) continues its stage I run's last checkpoint, so its curve is drawn at total steps."""
    cfg = run / "config.resolved.toml"
    if not cfg.exists():
        return 0
    init = tomllib.loads(cfg.read_text()).get("run", {}).get("init_from")
    if not init:
        return 0
    init = Path(init)
    if init.name.startswith("step-"):  # a checkpoint folder: <run>/checkpoints/step-N
        return int(init.name.split("-")[1]) + steps_before(init.parent.parent)
    done = checkpoints(init)
    return done[-1][0] + steps_before(init) if done else 0


def train_loss(run: Path, every: int = 50) -> list[tuple[int, float]]:
    """Training flow loss from metrics.jsonl, averaged over consecutive windows of `every` optimizer steps."""
    path = run / "metrics.jsonl"
    if not path.exists():
        return []
    windows: dict[int, list[float]] = {}
    for line in path.read_text().splitlines():
        m = json.loads(line)
        if "flow" in m and "eval" not in m:
            windows.setdefault((m["step"] - 1) // every, []).append(m["flow"])
    return [((w + 1) * every, sum(v) / len(v)) for w, v in sorted(windows.items())]


def plot(curves: dict, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FormatStrFormatter, LogLocator, NullFormatter

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (name, c) in enumerate(curves.items()):
        col = colors[i % len(colors)]
        if c["train"]:
            xs, ys = zip(*c["train"])
            axes[0].plot(xs, ys, color=col, label=name)
        pts = c["points"]
        if pts:
            xs = [p["step"] for p in pts]
            axes[1].plot(xs, [p["flow_from_z"] for p in pts], "o-", color=col, label=f"{name}: from z")
            fut = [(p["step"], p["flow_with_future"]) for p in pts if c.get("stage1") and p.get("flow_with_future")]
            if fut:
                axes[1].plot(*zip(*fut), "s--", color=col, label=f"{name}: with true O^c")
            sr = [(p["step"], p["success"], p["ci95"]) for p in pts if p.get("success") is not None]
            if sr:
                x, y, ci = zip(*sr)
                lo = [100 * (v - c_[0]) for v, c_ in zip(y, ci)]
                hi = [100 * (c_[1] - v) for v, c_ in zip(y, ci)]
                # Runs evaluated at the same steps are drawn a little apart so their intervals stay readable.
                dx = (i - (len(curves) - 1) / 2) * 0.01 * max(x)
                axes[2].errorbar([v + dx for v in x], [100 * v for v in y], yerr=[lo, hi], fmt="o-", color=col,
                                 capsize=3, label=f"{name} ({pts[-1].get('episodes', '?')} episodes a point)")
    axes[0].set(title="training flow loss", xlabel="optimizer step", ylabel="flow loss (velocity MSE)", yscale="log")
    axes[1].set(title="held-out flow loss (eval-layout demos)", xlabel="optimizer step",
                ylabel="flow loss (velocity MSE)", yscale="log")
    axes[2].set(title="closed-loop success, held-out layouts (95% Wilson)", xlabel="optimizer step",
                ylabel="success (%)", ylim=(0, 100))
    for ax in axes[:2]:  # log axes with labelled ticks at 1, 2, 5 of each decade
        ax.yaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
        ax.yaxis.set_major_formatter(FormatStrFormatter("%g"))
        ax.yaxis.set_minor_formatter(NullFormatter())
    for ax in axes:
        ax.grid(alpha=0.3)
        handles, _ = ax.get_legend_handles_labels()
        if handles:
            ax.legend(fontsize=8)
        else:
            ax.text(0.5, 0.5, "no points", ha="center", va="center", transform=ax.transAxes)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", action="append", required=True, help="NAME=RUN_DIR (repeatable); NAME containing "
                    "'stage1' also plots the loss with the true O^c")
    ap.add_argument("--offline-data", type=Path, required=True)
    ap.add_argument("--offline-batches", type=int, default=20)
    ap.add_argument("--tasks", default=None, help="default: the 10-task suite")
    ap.add_argument("--eval-episodes", type=int, default=0, help="closed-loop episodes per task per checkpoint (0: none)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--title", default="Meta-World learning curves")
    ap.add_argument("--wog", default=None)
    ap.add_argument("--threads", type=int, default=0, help="libtorch threads of each evaluation's server (0: its default)")
    args = ap.parse_args()
    wog = args.wog or str(Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target")) / "debug" / "wog")
    tasks = ",".join(t for t, _ in simlib.resolve_tasks(args.tasks))
    # The closed loop shows the policy what its data showed: the held-out demos' camera view, image size and cameras.
    view, size = bench_sim.data_recording(args.offline_data)
    ev = argparse.Namespace(tasks=tasks, eval_episodes=args.eval_episodes, shifts="none", videos=0, view=view,
                            size=size, wrist=bench_sim.data_has(args.offline_data, bench_sim.WRIST_KEY),
                            threads=args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    curves = {}
    for spec in args.run:
        name, run = spec.split("=", 1)
        run = Path(run)
        stage1 = "stage1" in name
        before = steps_before(run)
        pts = []
        for step, ck in checkpoints(run):
            bench_sim.log(f"{name} step {before + step}: held-out losses")
            m = bench_sim.offline(wog, ck, args.offline_data, ck / "offline.json", args.offline_batches)
            p = {"step": before + step, "flow_from_z": m["flow_from_z"], "flow_with_future": m.get("flow_with_future")}
            # Stage I acts from the true future's conditions, which a deployed policy does not have: no closed loop.
            if args.eval_episodes > 0 and not stage1:
                bench_sim.log(f"{name} step {before + step}: closed loop ({args.eval_episodes} episodes per task)")
                r = bench_sim.evaluate(wog, ck, ck / f"eval-{args.eval_episodes}", ev)["conditions"]["none"]
                k = sum(t["successes"] for t in r["tasks"].values())
                n = sum(t["episodes"] for t in r["tasks"].values())
                p.update(success=k / n, episodes=n, ci95=list(simlib.wilson_interval(k, n)),
                         per_task={t: v["rate"] for t, v in r["tasks"].items()})
            pts.append(p)
        curves[name] = {"run": str(run), "stage1": stage1, "steps_before": before, "points": pts,
                        "train": [(before + s, v) for s, v in train_loss(run)]}
    (args.out / "curves.json").write_text(json.dumps(curves, indent=1))
    plot(curves, args.out / "curves.png", args.title)
    bench_sim.log(f"wrote {args.out / 'curves.json'} and {args.out / 'curves.png'}")


if __name__ == "__main__":
    main()
