"""The tables and chart of a Meta-World comparison's summary (bench_sim, bench_lowlabel): success per task and
condition (mean ± sd over training seeds), suite averages and paired differences with their 95 % intervals
(stats.py), the held-out offline losses, and the bar chart."""

from __future__ import annotations

import statistics
import sys
from pathlib import Path

import stats

VARIANTS = ("vanilla", "wog", "no-cotrain")
# The paired differences the tables report, (a, b) for a − b.
PAIRS = (("wog", "vanilla"), ("no-cotrain", "vanilla"), ("wog", "no-cotrain"))


def offline_table(rows: dict[str, list[dict]], data: Path) -> str:
    lines = ["", f"Held-out losses on {data} (every 2nd episode of demos on the eval layouts; `wog train --eval-only`), "
             "mean ± sd over seeds: flow loss of the head from z alone, flow loss with the true future conditions "
             "[z; O^c] (the stage-I upper bound; meaningful for checkpoints whose Q-Former was trained), and the "
             "mean and lowest/highest per-query cosine between the predicted and the true O^c, beside the cosine a "
             "constant predictor (the held-out set's mean O^c) scores.", "",
             "| checkpoint | flow from z | flow with true O^c | cos(pred, O^c) mean | per-query min / max "
             "| cos(mean O^c, O^c) |",
             "|---|---|---|---|---|---|"]
    fmt = lambda xs: (f"{spread(xs)[0]:.4f} ± {spread(xs)[1]:.4f}" if len(xs) > 1 else f"{xs[0]:.4f}") if xs else "-"
    for name, ms in rows.items():
        fz = [m["flow_from_z"] for m in ms]
        ff = [m["flow_with_future"] for m in ms if m.get("flow_with_future") is not None]
        cm = [m["condition_cos_mean"] for m in ms if m.get("condition_cos_mean") is not None]
        pq = [q for m in ms for q in (m.get("condition_cos_per_query") or [])]
        mm = f"{min(pq):.3f} / {max(pq):.3f}" if pq else "-"
        c0 = [m["condition_cos_of_mean"] for m in ms if m.get("condition_cos_of_mean") is not None]
        lines.append(f"| {name} | {fmt(fz)} | {fmt(ff)} | {fmt(cm)} | {mm} | {fmt(c0)} |")
    return "\n".join(lines) + "\n"


def spread(xs: list[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (0 for one seed)."""
    return statistics.fmean(xs), (statistics.stdev(xs) if len(xs) > 1 else 0.0)


def tables(summary: dict, tasks: list[str], conditions: list[str], variants=VARIANTS, pairs=PAIRS) -> str:
    seeds = summary["seeds"]
    lines = [f"Success rate in % on held-out MT1 seed-1 layouts, mean ± standard deviation over training seeds "
             f"{', '.join(map(str, seeds))}; {summary['eval_episodes']} episodes per task, seed and condition"
             + (f" ({summary['shift_episodes']} under each shift: the first layouts)"
                if summary.get("shift_episodes", summary["eval_episodes"]) != summary["eval_episodes"] else "") + "; "
             f"16-step chunks, 8 executed. Expert: the scripted policies on the same layouts (the ceiling).", ""]
    short = [t.removesuffix("-v3") for t in tasks]
    for cond in conditions:
        lines += [f"**{cond}**", "", "| policy | " + " | ".join(short) + " | **avg** |",
                  "|---|" + "---|" * (len(tasks) + 1)]
        for v in ("expert", *variants):
            runs = summary["results"].get(v)
            if not runs:
                continue
            cells = []
            avgs = []
            for seed_res in runs:
                c = seed_res["conditions"].get(cond)
                if c:
                    avgs.append(100 * statistics.fmean(c["tasks"][t]["rate"] for t in tasks))
            for t in tasks:
                xs = [100 * r["conditions"][cond]["tasks"][t]["rate"] for r in runs if cond in r["conditions"]]
                m, s = spread(xs)
                cells.append(f"{m:.0f} ± {s:.0f}" if len(xs) > 1 else f"{m:.0f}")
            m, s = spread(avgs)
            avg = f"**{m:.1f} ± {s:.1f}**" if len(avgs) > 1 else f"**{m:.1f}**"
            lines.append(f"| {v} | " + " | ".join(cells) + f" | {avg} |")
        lines.append("")
    lines += interval_tables(summary, tasks, conditions, variants, pairs)
    t = summary["train_seconds"]
    lines.append("Training wall time per seed (minutes, mean over seeds): " + ", ".join(
        f"{k} {statistics.fmean(v) / 60:.1f}" for k, v in t.items() if v))
    return "\n".join(lines) + "\n"


def interval_tables(summary: dict, tasks: list[str], conditions: list[str], variants=VARIANTS,
                    pairs=PAIRS) -> list[str]:
    """Suite averages with 95 % hierarchical-bootstrap intervals (seeds, then layouts), and the paired differences
    between variants (same seeds, same layouts) with their intervals (sim/metaworld/stats.py)."""
    res = summary["results"]
    runs = {v: {c: [o for r in res.get(v, []) if (o := stats.outcomes(r, c, tasks)) is not None] for c in conditions}
            for v in ("expert", *variants)}
    lines = ["**Suite average with 95 % interval** (bootstrap over training seeds, then episodes; "
             "episodes per cell: seeds x episodes per task x tasks)", "",
             "| policy | " + " | ".join(conditions) + " |", "|---|" + "---|" * len(conditions)]
    for v in ("expert", *variants):
        if not any(runs[v][c] for c in conditions):
            continue
        cells = []
        for c in conditions:
            rs = runs[v][c]
            if not rs:
                cells.append("-")
                continue
            m, lo, hi = stats.suite_interval(rs)
            n = sum(int(r.size) for r in rs)
            cells.append(f"{m:.1f} [{lo:.1f}, {hi:.1f}] (n={n})")
        lines.append(f"| {v} | " + " | ".join(cells) + " |")
    # Each task's cell with its interval (the same bootstrap on that task alone), for the first condition.
    c0 = conditions[0]
    short = [t.removesuffix("-v3") for t in tasks]
    per_task = [f"| {v} | " + " | ".join(
        "{:.0f} [{:.0f}, {:.0f}]".format(*stats.suite_interval([r[i:i + 1] for r in runs[v][c0]])) for i in range(len(tasks)))
        + " |" for v in ("expert", *variants) if runs[v][c0]]
    if len(tasks) > 1 and per_task:
        lines += ["", f"**Per task with 95 % interval, {c0}** (the same bootstrap on each task's episodes alone)", "",
                  "| policy | " + " | ".join(short) + " |", "|---|" + "---|" * len(tasks), *per_task]
    diff_rows = []
    for a, b in pairs:
        cells = []
        for c in conditions:
            ra, rb = runs[a][c], runs[b][c]
            if not ra or len(ra) != len(rb):
                cells.append("-")
                continue
            d, lo, hi = stats.paired_difference(ra, rb)
            cells.append(f"{d:+.1f} [{lo:+.1f}, {hi:+.1f}]")
        if any(x != "-" for x in cells):
            diff_rows.append(f"| {a} − {b} | " + " | ".join(cells) + " |")
    if diff_rows:
        lines += ["", "**Paired differences in points with 95 % interval** (same training seeds, same layouts)", "",
                  "| difference | " + " | ".join(conditions) + " |", "|---|" + "---|" * len(conditions), *diff_rows]
    return lines + [""]


def bar_chart(summary: dict, tasks: list[str], conditions: list[str], path: Path, variants=VARIANTS) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib missing: no bar chart (pip install matplotlib into .venvs/sim)", file=sys.stderr)
        return
    import numpy as np

    cols = [t.removesuffix("-v3") for t in tasks] + ["avg"]
    fig, axes = plt.subplots(len(conditions), 1, figsize=(max(8, 1.1 * len(cols)), 3.2 * len(conditions)),
                             squeeze=False)
    names = [v for v in ("expert", *variants) if summary["results"].get(v)]
    w = 0.8 / max(1, len(names))
    for ax, cond in zip(axes[:, 0], conditions):
        x = np.arange(len(cols))
        for i, v in enumerate(names):
            runs = [r for r in summary["results"][v] if cond in r["conditions"]]
            per = [[100 * r["conditions"][cond]["tasks"][t]["rate"] for t in tasks] for r in runs]
            per = [row + [statistics.fmean(row)] for row in per]
            arr = np.array(per)
            ax.bar(x + (i - (len(names) - 1) / 2) * w, arr.mean(0), w, yerr=arr.std(0, ddof=1) if len(per) > 1 else None,
                   label=v, capsize=2)
        ax.set_xticks(x, cols, rotation=30, ha="right")
        ax.set_ylim(0, 105)
        ax.set_ylabel("success %")
        ax.set_xlabel("task (avg = mean over tasks; whiskers: std over training seeds)")
        shift = "no visual shift" if cond == "none" else f"{cond} shift"
        ax.set_title(f"Meta-World success on held-out layouts, {shift}")
        # Outside the axes: inside, the legend covered the bars of the tasks every policy solves.
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
