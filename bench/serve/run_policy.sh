#!/usr/bin/env bash
# Serving benchmark with a REAL policy: `wog serve` on a tiny-preset checkpoint (stage I then stage II, a few steps
# each on the synthetic task: 32x32 images, 16x2 chunks, 10 Euler steps), batching off (--max-batch 1) and on
# (--max-batch 8), beside the protocol-only servers in the same run: wog-serve-bench's deterministic backend (Rust)
# and openpi's WebsocketPolicyServer design serving a trivial policy (bench/serve/openpi_ref_server.py, Python).
# Usage: bash bench/serve/run_policy.sh [PYTHON]   (PYTHON: a venv with openpi-client==0.1.2 and websockets;
# default the sim venv). Env: WOG_BIN, WOG_SERVE_BENCH_BIN (prebuilt binaries), WORK (scratch dir), REQUESTS.
# Prints '# section' headers and JSON lines; summarise rounds with bench/serve/summarize.py.
set -euo pipefail
root="$(cd "$(dirname "$0")/../.." && pwd)"
py="${1:-$root/.venvs/sim/bin/python}"
cd "$root"
target="${CARGO_TARGET_DIR:-$root/target}"
wog="${WOG_BIN:-}"
if [ -z "$wog" ]; then cargo build -p wog-cli >&2; wog="$target/debug/wog"; fi
bin="${WOG_SERVE_BENCH_BIN:-}"
if [ -z "$bin" ]; then cargo build -p wog-serve --bin wog-serve-bench >&2; bin="$target/debug/wog-serve-bench"; fi
work="${WORK:-${TMPDIR:-/tmp}/wog-serve-policy-bench}"
requests="${REQUESTS:-80}"
warmup="${WARMUP:-3}" # per client
# libtorch intra-op threads of `wog serve` (OMP_NUM_THREADS); 1 avoids spinning worker threads on a loaded 2-core box.
threads="${SERVE_THREADS:-1}"
# CHECKPOINT=DIR serves that checkpoint instead (e.g. a Meta-World CPU-preset run, with SIZE=128 ACTION_DIM=4).
size="${SIZE:-32}" # the checkpoint's image size (the server refuses other sizes); 32 for the tiny preset
action_dim="${ACTION_DIM:-2}"
label="${LABEL:-tiny policy}"

ck="${CHECKPOINT:-$work/stage2}"
if [ ! -d "$ck/checkpoints" ]; then
  "$wog" train --config configs/train/stage1.toml --set run.steps=20 --set "run.out_dir=$work/stage1" \
    --set run.eval_every=1000 >&2
  "$wog" train --config configs/train/stage2.toml --set run.steps=20 --set "run.out_dir=$ck" \
    --set "run.init_from=$work/stage1" --set run.eval_every=1000 >&2
fi

run_suite() { # name port
  echo "# $1"
  "$py" bench/serve/client_latency.py "$2" "$requests" "$size" "$warmup"
  "$bin" load --url "ws://127.0.0.1:$2" --clients 1 --requests "$requests" --warmup "$warmup" --size "$size"
  "$bin" load --url "ws://127.0.0.1:$2" --clients 8 --requests $((requests / 4)) --warmup "$warmup" --size "$size"
  "$bin" load --url "ws://127.0.0.1:$2" --clients 32 --requests $((requests / 10)) --warmup "$warmup" --size "$size"
}
wait_port() { for _ in $(seq 300); do (echo > "/dev/tcp/127.0.0.1/$1") 2>/dev/null && return; sleep 0.1; done; echo "port $1 never opened" >&2; exit 1; }
pid=
trap '[ -n "$pid" ] && kill $pid 2>/dev/null || true' EXIT
stop() { kill "$pid"; wait "$pid" 2>/dev/null || true; pid=; }

for mb in 1 8; do
  OMP_NUM_THREADS=$threads "$wog" serve --checkpoint "$ck" --port 18710 --max-batch $mb 2>/dev/null & pid=$!
  wait_port 18710; run_suite "wog serve, $label, max_batch $mb ($threads libtorch thread)" 18710; stop
done

"$bin" server --port 18711 --horizon 16 --action-dim "$action_dim" & pid=$!
wait_port 18711; run_suite "wog-serve, trivial policy (protocol only)" 18711; stop

"$py" bench/serve/openpi_ref_server.py 18712 & pid=$!
wait_port 18712; run_suite "openpi WebsocketPolicyServer design (Python), trivial policy" 18712; stop
