"""Reach alone at three image resolutions (issue 12, twelfth session) and from a middle block of the tower (thirteenth), paired on the same 40 held-out layouts
(MT1 seed 1, layouts 0-39): `.venvs/sim/bin/python results/metaworld-reach-resolution/analyse.py`.
Each row: successes with a Wilson 95 % interval, and the paired difference to the 128 px run (bootstrap over layouts)."""
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "sim/metaworld"))
import simlib  # noqa: E402
import stats  # noqa: E402

HERE = Path(__file__).resolve().parent
ROWS = [
    ("128 px frames, tower at 128 px (9x9 patches)", "r128.json"),
    ("128 px frames upsampled, tower at 224 px (16x16)", "r224-up.json"),
    ("224 px frames, tower at 224 px (16x16)", "r224-native.json"),
    ("128 px, features of block 5 of 12 (thirteenth session)", "r128-block5.json"),
    ("scripted expert", "expert.json"),
]
T = ["reach-v3"]


def paired_table(rows, header, base_name, tasks=T):
    """Print rows of (label, eval.py results path): successes with a Wilson interval, and each row's paired
    difference to the first row (bootstrap over layouts)."""
    outcomes = [(label, stats.outcomes(json.loads(path.read_text()), "none", tasks)) for label, path in rows if path.exists()]
    base = outcomes[0][1]
    print(f"| {header} | success [95 %] | paired − {base_name}, points [95 %] |")
    print("|---|---|---|")
    for i, (label, x) in enumerate(outcomes):
        k, n = int(x.sum()), x.size
        lo, hi = simlib.wilson_interval(k, n)
        d = "" if i == 0 else "{:+.1f} [{:+.1f}, {:+.1f}]".format(*stats.paired_difference([x], [base]))
        print(f"| {label} | {k}/{n}, {100 * k / n:.0f} % [{100 * lo:.0f}, {100 * hi:.0f}] | {d} |")


if __name__ == "__main__":
    paired_table([(label, HERE / name) for label, name in ROWS], "run (training seed 0, 3000 steps)", "128 px")
