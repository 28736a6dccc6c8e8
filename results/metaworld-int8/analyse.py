"""int8 inference closed loop (issue 14): the seventh session's 12,000-step workspace-view policy (seed 0) acting
with `--dtype int8` against the same checkpoint in f32, paired on the same 100 held-out layouts (MT1 seed 1, 10 per
task): `.venvs/sim/bin/python results/metaworld-int8/analyse.py`."""
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "sim/metaworld"))
import bench_sim  # noqa: E402
import stats  # noqa: E402

T = bench_sim.DEFAULT_TASKS.split(",")
HERE = Path(__file__).resolve().parent
ROWS = [("f32 (results/metaworld-goal-tasks/ten-per-task/12k.json)", ROOT / "results/metaworld-goal-tasks/ten-per-task/12k.json"),
        ("int8 (`wog serve --dtype int8`)", HERE / "int8-12k-seed0.json")]
x = {name: stats.outcomes(json.load(open(p)), "none", T) for name, p in ROWS}
fmt = lambda t: f"{t[0]:.1f} [{t[1]:.1f}, {t[2]:.1f}]"  # noqa: E731
print("| dtype | success % [95 %] | " + " | ".join(t.removesuffix("-v3") for t in T) + " |")
print("|---" * (2 + len(T)) + "|")
for name, o in x.items():
    print(f"| {name} | {fmt(stats.suite_interval([o]))} | " + " | ".join(f"{100 * o[i].mean():.0f}" for i in range(len(T))) + " |")
(f, q) = x.values()
d = stats.paired_difference([q], [f])
print(f"\nint8 - f32, paired: {d[0]:+.1f} [{d[1]:+.1f}, {d[2]:+.1f}]")
