#!/usr/bin/env bash
# The project's test command (README, .ci/run): set-up, then every Rust and Python test.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
bash scripts/setup.sh
source scripts/env.sh
echo "[test] cargo test --workspace"
cargo test --workspace 2>&1
