#!/usr/bin/env bash
# Serving benchmark: wog-serve (Rust, deterministic test backend) vs openpi's WebsocketPolicyServer design in
# Python (bench/serve/openpi_ref_server.py, trivial policy computing the same function), same machine, same load.
# Usage: bash bench/serve/run.sh [PYTHON]   (PYTHON: a venv with openpi-client==0.1.2 and websockets; default the sim venv)
# Prints JSON lines; bench/results/serve.md records a run.
set -euo pipefail
root="$(cd "$(dirname "$0")/../.." && pwd)"
py="${1:-$root/.venvs/sim/bin/python}"
cd "$root"
bin="${WOG_SERVE_BENCH_BIN:-}"
if [ -z "$bin" ]; then
  cargo build --release -p wog-serve --bin wog-serve-bench >&2
  bin="${CARGO_TARGET_DIR:-$root/target}/release/wog-serve-bench"
fi
size="${SIZE:-224}"
requests="${REQUESTS:-300}"

run_suite() { # name port
  echo "# $1"
  "$py" bench/serve/client_latency.py "$2" "$requests" "$size"
  "$bin" load --url "ws://127.0.0.1:$2" --clients 1 --requests "$requests" --size "$size"
  "$bin" load --url "ws://127.0.0.1:$2" --clients 8 --requests $((requests / 4)) --size "$size"
  "$bin" load --url "ws://127.0.0.1:$2" --clients 32 --requests $((requests / 10)) --size "$size"
}
wait_port() { for _ in $(seq 100); do (echo > "/dev/tcp/127.0.0.1/$1") 2>/dev/null && return; sleep 0.1; done; echo "port $1 never opened" >&2; exit 1; }

echo "# codec (decode request + encode reply, in-process)"
"$bin" codec --size "$size"
"$py" bench/serve/codec_python.py "$size"

"$bin" server --port 18700 --io-threads 1 & pid=$!; trap 'kill $pid 2>/dev/null || true' EXIT
wait_port 18700; run_suite "wog-serve (1 I/O thread, max_batch 1)" 18700; kill $pid; wait $pid 2>/dev/null || true

"$bin" server --port 18701 --io-threads 2 & pid=$!
wait_port 18701; run_suite "wog-serve (2 I/O threads, max_batch 1)" 18701; kill $pid; wait $pid 2>/dev/null || true

"$py" bench/serve/openpi_ref_server.py 18702 & pid=$!
wait_port 18702; run_suite "openpi WebsocketPolicyServer design (Python)" 18702; kill $pid; wait $pid 2>/dev/null || true

# Cross-client batching with a backend whose forward pass costs a fixed 5 ms per call (batch of any size).
for mb in 1 8; do
  "$bin" server --port 18703 --delay-ms 5 --max-batch $mb --batch-timeout-ms 0 & pid=$!
  wait_port 18703; echo "# wog-serve, 5 ms/forward backend, max_batch $mb (batch_timeout_ms 0)"
  "$bin" load --url "ws://127.0.0.1:18703" --clients 32 --requests $((requests / 10)) --size "$size"
  kill $pid; wait $pid 2>/dev/null || true
done
