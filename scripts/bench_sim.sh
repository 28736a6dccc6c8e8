#!/usr/bin/env bash
# Issue 7's comparison, one command: vanilla vs WoG (stage I + II) vs w/o cotrain at the same step budget and
# data, 3 training seeds, closed loop on held-out Meta-World layouts (with visual shifts) through `wog serve`
# and the unmodified openpi client; table + bar chart. Arguments go to sim/metaworld/bench_sim.py
# (--steps, --seeds, --tasks, --eval-episodes, --shifts, --demos, --data, --out); an interrupted run continues.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
bash scripts/setup.sh
source scripts/env.sh
cargo build -q -p wog-cli
exec .venvs/sim/bin/python sim/metaworld/bench_sim.py "$@"
