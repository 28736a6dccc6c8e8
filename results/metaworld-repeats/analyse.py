"""The repeated-diffusion / EMA probes against the comparison's vanilla (results/metaworld-10x20-fast2), paired on
the same 50 held-out layouts per seed: `.venvs/sim/bin/python results/metaworld-repeats/analyse.py`."""
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / 'sim/metaworld'))
import stats  # noqa: E402
T = "reach-v3,push-v3,pick-place-v3,door-open-v3,drawer-open-v3,drawer-close-v3,button-press-topdown-v3,button-press-v3,window-open-v3,window-close-v3".split(',')
def load(p): return stats.outcomes(json.load(open(p)), 'none', T)
R = str(Path(__file__).resolve().parent)
base = {s: load(ROOT / f'results/metaworld-10x20-fast2/seed{s}/vanilla/results.json') for s in (0, 1)}
runs = {}
for name, seeds in [('rep4', [0]), ('rep8', [0, 1])]:
    for w in ('raw', 'ema'):
        xs = []
        for s in seeds:
            try: xs.append(load(f'{R}/seed{s}-{name}/results-{w}.json'))
            except FileNotFoundError: pass
        runs[f'{name}-{w}'] = xs
def fmt(t): return f"{t[0]:.1f} [{t[1]:.1f}, {t[2]:.1f}]"
def fmtd(t): return f"{t[0]:+.1f} [{t[1]:+.1f}, {t[2]:+.1f}]"
def goal(xs): return sum(x[:3].sum() for x in xs), sum(x[:3].size for x in xs)
def rest(xs): return sum(x[3:].sum() for x in xs), sum(x[3:].size for x in xs)
for name, xs in runs.items():
    if not xs: continue
    b = [base[s] for s in range(len(xs))]
    g, gn = goal(xs); r, rn = rest(xs)
    print(f"| {name} | {len(xs)} | {fmt(stats.suite_interval(xs))} | {int(g)}/{gn} | {int(r)}/{rn} | {fmtd(stats.paired_difference(xs, b))} |")
b = [base[0], base[1]]
g, gn = goal(b); r, rn = rest(b)
print(f"| baseline | 2 | {fmt(stats.suite_interval(b))} | {int(g)}/{gn} | {int(r)}/{rn} | |")
for n in ('rep4', 'rep8'):
    e, r_ = runs[f'{n}-ema'], runs[f'{n}-raw']
    k = min(len(e), len(r_))
    if k: print(n, 'ema - raw', fmtd(stats.paired_difference(e[:k], r_[:k])), 'seeds', k)
