#!/usr/bin/env bash
# The main job, end to end on a fresh machine: set-up; Meta-World demonstrations (scripted experts,
# LeRobot v3.0, h264); stage I then stage II of WoG on them; a one-off action from the shell; the policy
# served over the openpi protocol and driven closed-loop in Meta-World by the unmodified openpi client.
# Small budget by default (WOG_MAIN_TASKS, WOG_MAIN_EPISODES, WOG_MAIN_STEPS override it).
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
bash scripts/setup.sh
source scripts/env.sh
export MUJOCO_GL=egl
tasks="${WOG_MAIN_TASKS:-reach-v3}"
episodes="${WOG_MAIN_EPISODES:-10}"
steps="${WOG_MAIN_STEPS:-200}"
out=runs/main
mkdir -p "$out"

echo "[main] building wog"
cargo build -q -p wog-cli
wog="${CARGO_TARGET_DIR:-target}/debug/wog"

echo "[main] demonstrations: $tasks x $episodes (train layouts: MT1 seed 0)"
rm -rf "$out/data/metaworld"
.venvs/sim/bin/python sim/metaworld/gen_demos.py --tasks "$tasks" --episodes "$episodes" --out "$out/data/metaworld" --no-progress
"$wog" dataset info "$out/data/metaworld"

echo "[main] stage I ($steps steps)"
"$wog" train --config configs/train/metaworld/smoke-stage1.toml --set run.steps="$steps" 2>"$out/stage1.log"
echo "[main] stage II ($steps steps)"
"$wog" train --config configs/train/metaworld/smoke-stage2.toml --set run.steps="$steps" 2>"$out/stage2.log"
"$wog" plot "$out/stage2" --out "$out/stage2_curves.png"

echo "[main] one action chunk from the shell"
.venvs/sim/bin/python - "$out/frame.png" <<'PY'
import sys, numpy as np
from PIL import Image
Image.fromarray(np.full((128, 128, 3), 90, np.uint8)).save(sys.argv[1])
PY
"$wog" act --checkpoint "$out/stage2" --image "$out/frame.png" --prompt "reach the red goal" --resize > "$out/act.json"
head -c 300 "$out/act.json"; echo " …"

echo "[main] closed loop: wog serve + sim/metaworld/eval.py (held-out layouts: seed 1)"
port=$(.venvs/sim/bin/python -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
"$wog" serve --checkpoint "$out/stage2" --port "$port" --resize 2>"$out/serve.log" &
server=$!
trap 'kill $server 2>/dev/null || true' EXIT
.venvs/sim/bin/python sim/metaworld/eval.py --port "$port" --tasks "$tasks" --episodes "${WOG_MAIN_EVAL_EPISODES:-3}" --videos 1 --out "$out/eval"
echo
echo "[main] checkpoint: $out/stage2/checkpoints"
echo "[main] curves:     $out/stage2_curves.png"
echo "[main] table:      $out/eval/results.md"
echo "[main] videos:     $out/eval/"
