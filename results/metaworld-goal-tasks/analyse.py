"""The seventh session's goal-task probes (issue 12), each paired on the same 50 held-out layouts (MT1 seed 1, 5 per
task) with the run it changes one thing of, then the same seed-0 checkpoints at 10 episodes per task (layouts 0-9,
`ten-per-task/`): `.venvs/sim/bin/python results/metaworld-goal-tasks/analyse.py`.
The full view's runs are the sixth session's (results/metaworld-repeats/seed*-rep8, EMA weights); the earlier
state-given head is the fourth session's (results/metaworld-budget/oracle-ada, 3000 steps, no repeats, no EMA)."""
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "sim/metaworld"))
import bench_sim  # noqa: E402
import stats  # noqa: E402

T = bench_sim.DEFAULT_TASKS.split(",")
HERE = Path(__file__).resolve().parent
FULL = ROOT / "results/metaworld-repeats/seed0-rep8/results-ema.json"
# (name, results.json, the run it is paired with)
ROWS = [
    ("full view, repeats 8 + EMA, 6000 steps", FULL, None),
    ("workspace view, the same", HERE / "workspace-seed0/results.json", FULL),
    ("workspace view, 12000 steps", HERE / "workspace-12k-seed0/results.json", HERE / "workspace-seed0/results.json"),
    ("state-given head, 3000 steps (4th session)", ROOT / "results/metaworld-budget/oracle-ada/results.json", None),
    ("state-given head, repeats 8 + EMA, 6000 steps", HERE / "oracle-rep8-seed0/results.json",
     ROOT / "results/metaworld-budget/oracle-ada/results.json"),
]


def load(p):
    return stats.outcomes(json.load(open(p)), "none", T)


fmt = lambda t: f"{t[0]:.1f} [{t[1]:.1f}, {t[2]:.1f}]"
fmtd = lambda t: f"{t[0]:+.1f} [{t[1]:+.1f}, {t[2]:+.1f}]"
print("| run (seed 0) | success % [95 %] | " + " | ".join(t.removesuffix("-v3") for t in T) + " | paired − the row it changes |")
print("|---" * (3 + len(T)) + "|")
for name, p, ref in ROWS:
    if not p.exists():
        continue
    x = load(p)
    cells = [f"{100 * x[i].mean():.0f}" for i in range(len(T))]
    d = fmtd(stats.paired_difference([x], [load(ref)])) if ref is not None else ""
    print(f"| {name} | {fmt(stats.suite_interval([x]))} | " + " | ".join(cells) + f" | {d} |")

TEN = HERE / "ten-per-task"
NAMES = {"full": "RGB, full view, repeats 8 + EMA, 6000 steps", "6k": "RGB, workspace view, the same",
         "12k": "RGB, workspace view, 12,000 steps", "oracle": "state-given head, repeats 8 + EMA, 6000 steps"}
ten = {k: load(TEN / f"{k}.json") for k in NAMES}
print()
print("| run (seed 0, 100 episodes) | success % [95 %] | " + " | ".join(t.removesuffix("-v3") for t in T) + " |")
print("|---" * (2 + len(T)) + "|")
for k, name in NAMES.items():
    x = ten[k]
    print(f"| {name} | {fmt(stats.suite_interval([x]))} | " + " | ".join(f"{100 * x[i].mean():.0f}" for i in range(len(T))) + " |")
print()
for a, b in (("6k", "full"), ("12k", "6k"), ("12k", "full"), ("oracle", "12k")):
    print(f"{a} - {b}: {fmtd(stats.paired_difference([ten[a]], [ten[b]]))}")

# Eighth session: the 12,000-step recipe's second training seed on the same 100 layouts, and the expert there.
s1 = load(TEN / "12k-seed1.json")
print()
print(f"12k, seed 1: {fmt(stats.suite_interval([s1]))}; " + " ".join(f"{t.removesuffix('-v3')} {100 * s1[i].mean():.0f}" for i, t in enumerate(T)))
print(f"12k, seeds 0-1 (200 episodes): {fmt(stats.suite_interval([ten['12k'], s1]))}")
print(f"expert on the same layouts: {fmt(stats.suite_interval([load(TEN / 'expert.json')]))}")

GOAL = [0, 1, 2]
REST = [i for i in range(len(T)) if i not in GOAL]


def against(name, x, refs):
    """One seed-0 run on the 100 layouts: its rate per task, then paired with each run it changes one thing of."""
    print()
    print(f"{name}, seed 0: {fmt(stats.suite_interval([x]))}; "
          + " ".join(f"{t.removesuffix('-v3')} {100 * x[i].mean():.0f}" for i, t in enumerate(T)))
    for ref in refs:
        print(f"{name} - {ref}, seed 0, paired: {fmtd(stats.paired_difference([x], [ten[ref]]))}")
        for part, idx in (("goal tasks", GOAL), ("the other seven", REST)):
            print(f"  {part}: {x[idx].sum():.0f} vs {ten[ref][idx].sum():.0f} of {x[idx].size}")


# Ninth session: the same recipe with the DiT cross-attending the LM's image positions beside z
# (`model_patch.head.image_tokens = true`), training seed 0, on the same 100 layouts as the 12k seed-0 run.
if (TEN / "12k-image-seed0.json").exists():
    against("12k + image tokens", load(TEN / "12k-image-seed0.json"), ["12k"])

# Eleventh session: the 6000-step recipe, seed 0, with the goal tasks' episodes drawn 3x as often as the others'
# (`data.task_weights`: the goal tasks 9/16 of each batch instead of 3/10), on the same 100 layouts as the 6000- and
# 12,000-step seed-0 runs above.
if (TEN / "6k-tw3-seed0.json").exists():
    against("6k + goal tasks weighted 3", load(TEN / "6k-tw3-seed0.json"), ["6k", "12k"])
