#!/usr/bin/env bash
# The project's test command (README, .ci/run): set-up, then every Rust and Python test.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
bash scripts/setup.sh
source scripts/env.sh
# A test run from a clean clone gains nothing from incremental caches, and they cost ~3 GB of disk.
export CARGO_INCREMENTAL="${CARGO_INCREMENTAL:-0}"
echo "[test] disk free where target/ goes: $(df -h "${CARGO_TARGET_DIR:-$root}" | awk 'NR==2 {print $4}')"
echo "[test] cargo test --workspace"
cargo test --workspace 2>&1
# Python tests: the Meta-World side (gen_demos, eval through the unmodified openpi client) and wog_client's chunking.
# Both folders hold tests, so pytest's exit 5 ("no tests collected") is a failure here like any other non-zero exit.
echo "[test] pytest sim/metaworld/tests python/wog_client/tests"
PYTHONPATH=python MUJOCO_GL=egl .venvs/sim/bin/python -m pytest sim/metaworld/tests python/wog_client/tests -q
# Issue 7's smoke test of the main job's plumbing (not its success rate): demos for 1 task x 2 episodes,
# 30 steps of each stage on them, one closed-loop episode through `wog serve` and the openpi client.
echo "[test] main-job smoke: scripts/main.sh at a tiny budget"
# It reuses the wog binary that cargo test built for wog-cli's tests: `cargo build -p wog-cli` alone resolves other
# dependency features and would rebuild arrow, image, ... (about 3 minutes on 2 cores).
# It runs in a folder of its own under target/ and must leave a user's runs/main alone: a marker file placed
# there before (in a run folder this test creates if there is none) has to survive it.
smoke="${CARGO_TARGET_DIR:-$root/target}/main-smoke"
mkdir -p runs/main
marker="runs/main/.test-marker-$$"
touch "$marker"
WOG_MAIN_OUT="$smoke" WOG_BIN="${CARGO_TARGET_DIR:-$root/target}/debug/wog" WOG_NO_PROGRESS=1 WOG_MAIN_EPISODES=2 WOG_MAIN_STEPS=30 WOG_MAIN_EVAL_EPISODES=1 bash scripts/main.sh
if [ ! -f "$marker" ]; then
  echo "[test] FAILED: the main-job smoke test touched runs/main (the marker $marker is gone)" >&2
  exit 1
fi
rm -f "$marker"
rmdir runs/main 2>/dev/null || true
echo "[test] the main-job smoke ran in $smoke and left runs/main alone"
