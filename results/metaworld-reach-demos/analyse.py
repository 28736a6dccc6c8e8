"""Reach alone from 20 against 40 demonstrations at the same epochs (issue 12, thirteenth session), paired on the same
40 held-out layouts (MT1 seed 1, layouts 0-39): `.venvs/sim/bin/python results/metaworld-reach-demos/analyse.py`.
Each row: successes with a Wilson 95 % interval, and the paired difference to the 20-demo run (bootstrap over layouts)."""
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "sim/metaworld"))
import simlib  # noqa: E402
import stats  # noqa: E402

HERE = Path(__file__).resolve().parent
ROWS = [
    ("20 demos (1,523 frames), 3000 steps", HERE.parent / "metaworld-reach-resolution/r128.json"),
    ("40 demos (3,070 frames), 6000 steps", HERE / "demos40-6k.json"),
    ("scripted expert", HERE.parent / "metaworld-reach-resolution/expert.json"),
]
T = ["reach-v3"]


def load(path):
    return stats.outcomes(json.loads(path.read_text()), "none", T)


base = load(ROWS[0][1])
print("| run (training seed 0, the same epochs) | success [95 %] | paired − 20 demos, points [95 %] |")
print("|---|---|---|")
for label, path in ROWS:
    if not path.exists():
        continue
    x = load(path)
    k, n = int(x.sum()), x.size
    lo, hi = simlib.wilson_interval(k, n)
    d = "" if path == ROWS[0][1] else "{:+.1f} [{:+.1f}, {:+.1f}]".format(*stats.paired_difference([x], [base]))
    print(f"| {label} | {k}/{n}, {100 * k / n:.0f} % [{100 * lo:.0f}, {100 * hi:.0f}] | {d} |")
