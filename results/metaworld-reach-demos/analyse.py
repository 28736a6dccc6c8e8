"""Reach alone from 20 against 40 demonstrations at the same epochs (issue 12, thirteenth session), paired on the same
40 held-out layouts (MT1 seed 1, layouts 0-39): `.venvs/sim/bin/python results/metaworld-reach-demos/analyse.py`.
Each row: successes with a Wilson 95 % interval, and the paired difference to the 20-demo run (bootstrap over layouts)."""
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1] / "sim/metaworld"))
import stats  # noqa: E402

ROWS = [
    ("20 demos (1,523 frames), 3000 steps", HERE.parent / "metaworld-reach-resolution/r128.json"),
    ("40 demos (3,070 frames), 6000 steps", HERE / "demos40-6k.json"),
    ("scripted expert", HERE.parent / "metaworld-reach-resolution/expert.json"),
]

if __name__ == "__main__":
    stats.paired_table(ROWS, "run (training seed 0, the same epochs)", "20 demos", ["reach-v3"])
