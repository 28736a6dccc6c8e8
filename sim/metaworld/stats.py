"""Intervals for closed-loop success rates (issue 12: evaluation with power).

A variant's success on the suite is the mean over tasks of each task's success rate, pooled over training seeds.
Its uncertainty has two sources: which seeds were trained, and which layouts were drawn. The 95 % intervals here
come from a hierarchical bootstrap: resample the training seeds with replacement, then, within each (seed, task),
the episodes (layouts) with replacement. A difference between two variants is *paired*: both were evaluated on
the same layouts (episode i of a task is MT1 layout i for every policy), so the same seed and episode indices
are drawn for both in every resample, and the interval is that of the difference, not of two separate rates.
"""

from __future__ import annotations

import numpy as np

N_BOOT = 4000


def outcomes(result: dict, cond: str, tasks: list[str]) -> np.ndarray | None:
    """One eval.py results.json -> [tasks, episodes] bool outcomes for condition `cond` (None if absent or
    without per-episode outcomes)."""
    c = result.get("conditions", {}).get(cond)
    if not c or any("per_episode" not in c["tasks"].get(t, {}) for t in tasks):
        return None
    rows = [c["tasks"][t]["per_episode"] for t in tasks]
    n = min(len(r) for r in rows)
    return np.array([r[:n] for r in rows], dtype=float)


def _stack(runs: list[np.ndarray]) -> np.ndarray:
    """[seeds, tasks, episodes], episodes cut to the smallest count."""
    n = min(r.shape[1] for r in runs)
    return np.stack([r[:, :n] for r in runs])


def _resample(x: np.ndarray, seeds: np.ndarray, eps: np.ndarray) -> np.ndarray:
    """x [S, T, E]; seeds [B, S]; eps [B, S, T, E] -> the suite average of each resample, [B]."""
    picked = x[seeds]  # [B, S, T, E]
    vals = np.take_along_axis(picked, eps, axis=3)
    return vals.mean(axis=(1, 3)).mean(axis=1)


def _draws(shape: tuple[int, int, int], rng: np.random.Generator, n_boot: int) -> tuple[np.ndarray, np.ndarray]:
    s, t, e = shape
    seeds = rng.integers(0, s, size=(n_boot, s)) if s > 1 else np.zeros((n_boot, 1), dtype=int)
    eps = rng.integers(0, e, size=(n_boot, s, t, e))
    return seeds, eps


def suite_interval(runs: list[np.ndarray], n_boot: int = N_BOOT, seed: int = 0) -> tuple[float, float, float]:
    """runs: per training seed, [tasks, episodes] outcomes -> (mean %, 2.5 %, 97.5 %) of the suite average."""
    x = _stack(runs)
    rng = np.random.default_rng(seed)
    boots = _resample(x, *_draws(x.shape, rng, n_boot))
    lo, hi = np.percentile(boots, [2.5, 97.5])
    return 100 * float(x.mean(axis=2).mean()), 100 * float(lo), 100 * float(hi)


def paired_difference(a: list[np.ndarray], b: list[np.ndarray], n_boot: int = N_BOOT,
                      seed: int = 0) -> tuple[float, float, float]:
    """Suite average of a − b in points with its paired 95 % interval. a and b: per training seed (same order),
    [tasks, episodes] outcomes on the same layouts."""
    if len(a) != len(b):
        raise ValueError(f"paired difference needs the same seeds: {len(a)} vs {len(b)} runs")
    n = min(min(r.shape[1] for r in a), min(r.shape[1] for r in b))
    xa, xb = _stack([r[:, :n] for r in a]), _stack([r[:, :n] for r in b])
    rng = np.random.default_rng(seed)
    draws = _draws(xa.shape, rng, n_boot)
    d = _resample(xa, *draws) - _resample(xb, *draws)
    lo, hi = np.percentile(d, [2.5, 97.5])
    point = xa.mean(axis=2).mean() - xb.mean(axis=2).mean()
    return 100 * float(point), 100 * float(lo), 100 * float(hi)


def paired_table(rows: list, header: str, base_name: str, tasks: list[str], cond: str = "none") -> None:
    """Print a markdown table of rows (label, eval.py results.json path; missing files are skipped): successes with
    a Wilson 95 % interval, and each row's paired difference to the first row (one seed each, bootstrap over layouts)."""
    import json

    from simlib import wilson_interval

    got = [(label, outcomes(json.loads(path.read_text()), cond, tasks)) for label, path in rows if path.exists()]
    base = got[0][1]
    print(f"| {header} | success [95 %] | paired − {base_name}, points [95 %] |")
    print("|---|---|---|")
    for i, (label, x) in enumerate(got):
        k, n = int(x.sum()), x.size
        lo, hi = wilson_interval(k, n)
        d = "" if i == 0 else "{:+.1f} [{:+.1f}, {:+.1f}]".format(*paired_difference([x], [base]))
        print(f"| {label} | {k}/{n}, {100 * k / n:.0f} % [{100 * lo:.0f}, {100 * hi:.0f}] | {d} |")


def policy_outcomes(files: list[tuple[str, dict]], cond: str) -> tuple[list[np.ndarray], list[str]]:
    """One policy's training seeds, (path, eval.py results) in seed order -> (per seed [tasks, episodes] outcomes
    of `cond`, the task names). The tasks are the first file's."""
    tasks = list(files[0][1]["conditions"].get(cond, {}).get("tasks", {}))
    runs = []
    for path, res in files:
        x = outcomes(res, cond, tasks) if tasks else None
        if x is None:
            raise SystemExit(f"error: {path}: no per-episode outcomes for condition {cond!r} of tasks {tasks}")
        runs.append(x)
    return runs, tasks


def main() -> None:
    """`stats.py A B [...]`: each policy's suite average with its interval, and every policy after the first
    against the first, paired on training seeds and layouts. A policy is one eval.py results.json, or its
    training seeds' files joined by commas (`s0.json,s1.json,s2.json`; the same seed order for every policy)."""
    import argparse
    import json
    from pathlib import Path

    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("policies", nargs="+", help="eval.py results.json files, one policy each (comma-joined: its "
                    "training seeds); the first is the reference")
    ap.add_argument("--cond", default="none", help="visual conditions to compare, comma-separated (default: none)")
    args = ap.parse_args()
    files = [[(p, json.loads(Path(p).read_text())) for p in arg.split(",") if p] for arg in args.policies]
    for cond in args.cond.split(","):
        pols = [policy_outcomes(f, cond) for f in files]
        tasks = pols[0][1]
        print(f"condition {cond}: {len(tasks)} tasks ({', '.join(tasks)})")
        print(f"{'policy':<60} {'seeds':>5} {'episodes':>8} {'avg [95 %]':>22} {'vs first, paired':>24}   per task")
        ref = pols[0][0]
        for f, (runs, t) in zip(files, pols):
            first = f[0][0]
            if t != tasks:
                raise SystemExit(f"error: {first}: tasks {t} differ from the first policy's {tasks}")
            m, lo, hi = suite_interval(runs)
            diff = "" if runs is ref else "{:+.1f} [{:+.1f}, {:+.1f}]".format(*paired_difference(runs, ref))
            cells = " ".join(f"{100 * v:.0f}" for v in _stack(runs).mean(axis=(0, 2)))
            name = first if len(first) <= 60 else "…" + first[-59:]
            eps = sum(r.size for r in runs)
            print(f"{name:<60} {len(runs):>5} {eps:>8} {f'{m:.1f} [{lo:.1f}, {hi:.1f}]':>22} {diff:>24}   {cells}")


if __name__ == "__main__":
    main()
