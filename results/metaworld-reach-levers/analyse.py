"""Reach alone, 20 demos, 3000 steps (issue 12, fifteenth session): what moves held-out reach — augmented views of the
cached frames, the conditions in the DiT's adaLN, weight decay, every patch token into the LM, a trained keypoint tower (sixteenth and
seventeenth sessions), a wrist camera (twentieth and twenty-first), and the same head given the true state — paired on the
40 held-out layouts of `../metaworld-reach-resolution/` (MT1 seed 1, layouts 0-39):
`.venvs/sim/bin/python results/metaworld-reach-levers/analyse.py`.
Each row: successes with a Wilson 95 % interval, and the paired difference to the seed-0 default run (bootstrap over
layouts); the seed-1 and seed-2 default rows are that difference for training noise alone. The second table matches
seeds as well as layouts."""
import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1] / "sim/metaworld"))
import stats  # noqa: E402

ROWS = [
    ("default recipe, seed 0 (twelfth session)", HERE.parent / "metaworld-reach-resolution/r128.json"),
    ("default recipe, **seed 1**", HERE / "base-s1.json"),
    ("default recipe, **seed 2**", HERE / "base-s2.json"),
    ("8 cached views (crop 0.9 + colour jitter), seed 0", HERE / "views8-s0.json"),
    ("z and state in every block's adaLN, seed 0", HERE / "adaln-s0.json"),
    ("weight decay 0.5, seed 0", HERE / "wd-s0.json"),
    ("all 81 patch tokens into the LM (`vision_pool = 9`), seed 0", HERE / "pool9-s0.json"),
    ("all 81 patch tokens into the LM, seed 1", HERE / "pool9-s1.json"),
    ("all 81 patch tokens into the LM, seed 2", HERE / "pool9-s2.json"),
    ("keypoint tower (`vlm.keypoints = {}`), seed 0", HERE / "kp-s0.json"),
    ("keypoint tower, seed 1", HERE / "kp-s1.json"),
    ("keypoint tower + pixel augmentation (crop 0.9 + colour jitter), seed 0", HERE / "kpaug-s0.json"),
    ("keypoint tower + pixel augmentation, seed 1", HERE / "kpaug-s1.json"),
    ("keypoint tower, its tokens also added to z (`to_z`), seed 0", HERE / "kpz-s0.json"),
    ("keypoint tower added to z, seed 1", HERE / "kpz-s1.json"),
    ("state decoder: 39-D environment state from z, seed 0", HERE / "sd-s0.json"),
    ("… with the keypoint tower, seed 0", HERE / "sdkp-s0.json"),
    ("state decoder from the keypoint coordinates, seed 0", HERE / "sdkpin-s0.json"),
    ("… and the tower added to z (`to_z`), seed 0", HERE / "sdkpinz-s0.json"),
    ("… the goal alone (`state_target_dims = [36, 37, 38]`), seed 0", HERE / "sdgoal-s0.json"),
    ("… the goal alone, weight 10, seed 0", HERE / "sdgoal10-s0.json"),
    ("… the goal alone + 200 action-free layouts (half of each batch), seed 0", HERE / "sdaf-s0.json"),
    ("… the layouts as a quarter of each batch, 4000 steps, seed 0", HERE / "sdaf25-s0.json"),
    ("demos from hand starts within 8 cm of home (`--start-jitter 0.08`), seed 0", HERE / "jitter8-s0.json"),
    ("default recipe, seed 0, trained again on a Zen 1 EPYC (nineteenth session)", HERE / "base-s0-zen1.json"),
    ("a second camera at the wrist (`--wrist`, `vlm.cameras = 2`), seed 0", HERE / "wrist-s0.json"),
    ("a second camera at the wrist, seed 1", HERE / "wrist-s1.json"),
    ("a second camera at the wrist, seed 2", HERE / "wrist-s2.json"),
    ("WoG (stage I 1500 + stage II 1500 steps), seed 0", HERE / "wog-s0.json"),
    ("WoG with the keypoint tower, seed 0", HERE / "wogkp-s0.json"),
    ("head given the true 39-D state instead of z, seed 0", HERE / "oracle-s0.json"),
    ("… and the state in every block's adaLN, seed 0", HERE / "oracle-adaln-s0.json"),
    ("scripted expert", HERE.parent / "metaworld-reach-resolution/expert.json"),
]


def matched_seeds(label, runs, base):
    """A change's seeds against the default's same seeds (those with both files): the paired difference over seeds
    and layouts."""
    pairs = [(r, b) for r, b in zip(runs, base) if r.exists() and b.exists()]
    load = lambda p: stats.outcomes(json.loads(p.read_text()), "none", ["reach-v3"])  # noqa: E731
    x, b = [load(r) for r, _ in pairs], [load(q) for _, q in pairs]
    d = stats.paired_difference(x, b)
    print(f"| {label}, {len(pairs)} seeds | {sum(int(r.sum()) for r in x)}/{sum(r.size for r in x)} against "
          f"{sum(int(r.sum()) for r in b)}/{sum(r.size for r in b)} | {d[0]:+.1f} [{d[1]:+.1f}, {d[2]:+.1f}] |")


if __name__ == "__main__":
    stats.paired_table(ROWS, "run (reach alone, 20 demos, 3000 steps)", "seed-0 default", ["reach-v3"])
    print()
    print("| change | successes | paired − the default on the same seeds, points [95 %] |")
    print("|---|---|---|")
    base = [HERE.parent / "metaworld-reach-resolution/r128.json", HERE / "base-s1.json", HERE / "base-s2.json"]
    matched_seeds("all 81 patch tokens into the LM", [HERE / f"pool9-s{s}.json" for s in range(3)], base)
    for name, label in [("kp", "keypoint tower"), ("kpaug", "keypoint tower + pixel augmentation"),
                        ("kpz", "keypoint tower added to z"), ("wrist", "a second camera at the wrist")]:
        matched_seeds(label, [HERE / f"{name}-s{s}.json" for s in range(3)], base)
