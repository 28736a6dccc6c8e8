#!/usr/bin/env bash
# The project's test command (README, .ci/run): set-up, then every Rust and Python test.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
bash scripts/setup.sh
source scripts/env.sh
echo "[test] cargo test --workspace"
cargo test --workspace 2>&1
# Python tests: the Meta-World side (gen_demos, eval through the unmodified openpi client) and wog_client's chunking.
# Both folders hold tests, so pytest's exit 5 ("no tests collected") is a failure here like any other non-zero exit.
echo "[test] pytest sim/metaworld/tests python/wog_client/tests"
PYTHONPATH=python MUJOCO_GL=egl .venvs/sim/bin/python -m pytest sim/metaworld/tests python/wog_client/tests -q
