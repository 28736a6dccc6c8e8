"""Reach alone at three image resolutions (issue 12, twelfth session) and from a middle block of the tower (thirteenth), paired on the same 40 held-out layouts
(MT1 seed 1, layouts 0-39): `.venvs/sim/bin/python results/metaworld-reach-resolution/analyse.py`.
Each row: successes with a Wilson 95 % interval, and the paired difference to the 128 px run (bootstrap over layouts)."""
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "sim/metaworld"))
import stats  # noqa: E402

HERE = Path(__file__).resolve().parent
ROWS = [
    ("128 px frames, tower at 128 px (9x9 patches)", "r128.json"),
    ("128 px frames upsampled, tower at 224 px (16x16)", "r224-up.json"),
    ("224 px frames, tower at 224 px (16x16)", "r224-native.json"),
    ("128 px, features of block 5 of 12 (thirteenth session)", "r128-block5.json"),
    ("scripted expert", "expert.json"),
]


if __name__ == "__main__":
    stats.paired_table([(label, HERE / name) for label, name in ROWS], "run (training seed 0, 3000 steps)", "128 px",
                       ["reach-v3"])
