"""Reach alone, 20 demos, 3000 steps (issue 12, fifteenth session): what moves held-out reach — augmented views of the
cached frames, the conditions in the DiT's adaLN, weight decay, every patch token into the LM, and the same head given
the true state — paired on the
40 held-out layouts of `../metaworld-reach-resolution/` (MT1 seed 1, layouts 0-39):
`.venvs/sim/bin/python results/metaworld-reach-levers/analyse.py`.
Each row: successes with a Wilson 95 % interval, and the paired difference to the seed-0 default run (bootstrap over
layouts); the seed-1 default row is that difference for training noise alone."""
import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1] / "sim/metaworld"))
import stats  # noqa: E402

ROWS = [
    ("default recipe, seed 0 (twelfth session)", HERE.parent / "metaworld-reach-resolution/r128.json"),
    ("default recipe, **seed 1**", HERE / "base-s1.json"),
    ("8 cached views (crop 0.9 + colour jitter), seed 0", HERE / "views8-s0.json"),
    ("z and state in every block's adaLN, seed 0", HERE / "adaln-s0.json"),
    ("weight decay 0.5, seed 0", HERE / "wd-s0.json"),
    ("all 81 patch tokens into the LM (`vision_pool = 9`), seed 0", HERE / "pool9-s0.json"),
    ("all 81 patch tokens into the LM, seed 1", HERE / "pool9-s1.json"),
    ("head given the true 39-D state instead of z, seed 0", HERE / "oracle-s0.json"),
    ("… and the state in every block's adaLN, seed 0", HERE / "oracle-adaln-s0.json"),
    ("scripted expert", HERE.parent / "metaworld-reach-resolution/expert.json"),
]


def two_seeds(label, runs, base):
    """Two seeds of a change against the default's same two seeds: the paired difference over seeds and layouts."""
    x = [stats.outcomes(json.loads(p.read_text()), "none", ["reach-v3"]) for p in runs]
    b = [stats.outcomes(json.loads(p.read_text()), "none", ["reach-v3"]) for p in base]
    d = stats.paired_difference(x, b)
    print(f"| {label} | {sum(int(r.sum()) for r in x)}/{sum(r.size for r in x)} against "
          f"{sum(int(r.sum()) for r in b)}/{sum(r.size for r in b)} | {d[0]:+.1f} [{d[1]:+.1f}, {d[2]:+.1f}] |")


if __name__ == "__main__":
    stats.paired_table(ROWS, "run (reach alone, 20 demos, 3000 steps)", "seed-0 default", ["reach-v3"])
    print()
    print("| change, seeds 0 and 1 | successes | paired − the default's seeds 0 and 1, points [95 %] |")
    print("|---|---|---|")
    base = [HERE.parent / "metaworld-reach-resolution/r128.json", HERE / "base-s1.json"]
    two_seeds("all 81 patch tokens into the LM", [HERE / "pool9-s0.json", HERE / "pool9-s1.json"], base)
