"""10 episodes per task (layouts 0-9 of MT1 seed 1, 100 per policy) of the seventh session's seed-0 checkpoints,
paired: `.venvs/sim/bin/python results/metaworld-goal-tasks/ten-per-task/analyse.py`."""
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT / "sim/metaworld"))
import bench_sim  # noqa: E402
import stats  # noqa: E402

T = bench_sim.DEFAULT_TASKS.split(",")
HERE = Path(__file__).resolve().parent
NAMES = {"full": "RGB, full view, repeats 8 + EMA, 6000 steps", "6k": "RGB, workspace view, the same",
         "12k": "RGB, workspace view, 12,000 steps", "oracle": "state-given head, repeats 8 + EMA, 6000 steps"}
runs = {k: stats.outcomes(json.load(open(HERE / f"{k}.json")), "none", T) for k in NAMES}
fmt = lambda t: f"{t[0]:.1f} [{t[1]:.1f}, {t[2]:.1f}]"
fmtd = lambda t: f"{t[0]:+.1f} [{t[1]:+.1f}, {t[2]:+.1f}]"
print("| run (seed 0, 100 episodes) | success % [95 %] | " + " | ".join(t.removesuffix("-v3") for t in T) + " |")
print("|---" * (2 + len(T)) + "|")
for k, name in NAMES.items():
    x = runs[k]
    print(f"| {name} | {fmt(stats.suite_interval([x]))} | " + " | ".join(f"{100 * x[i].mean():.0f}" for i in range(len(T))) + " |")
print()
for a, b in (("6k", "full"), ("12k", "6k"), ("12k", "full"), ("oracle", "12k")):
    print(f"{a} - {b}: {fmtd(stats.paired_difference([runs[a]], [runs[b]]))}")
