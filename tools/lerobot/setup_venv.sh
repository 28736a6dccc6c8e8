#!/usr/bin/env bash
# Throwaway venv with LeRobot 0.4.4 for tools/lerobot/check_compat.py and bench_lerobot.py. NOT used by CI.
# lerobot's declared dependencies pull ~8 GB of CUDA torch; instead it is installed with --no-deps, plus the light
# packages LeRobotDataset actually imports, and the project's CPU torch 2.13 is reused through a .pth file that
# puts /work/main/.venv's site-packages on sys.path (same Python 3.11 interpreter).
# Usage: tools/lerobot/setup_venv.sh [VENV=/work/lerobot-venv]
set -euo pipefail
VENV=${1:-/work/lerobot-venv}
ROOT=$(cd "$(dirname "$0")/../.." && pwd)
PY=${PYTHON:-python3.11}
"$PY" -m venv "$VENV"
SP=$("$VENV/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
echo "$ROOT/.venv/lib/python3.11/site-packages" > "$SP/zz_project_torch.pth"
"$VENV/bin/pip" install -q --no-deps lerobot==0.4.4 torchvision==0.28.0 torchcodec==1.0.0 accelerate==1.16.0 \
    psutil==7.2.2 safetensors==0.8.0
"$VENV/bin/pip" install -q "datasets==4.8.5" "huggingface-hub==0.35.3" "pandas==2.3.3" "pyarrow==26.0.1" \
    jsonlines==4.0.0 draccus==0.10.0 "packaging==25.0" termcolor==3.4.0 deepdiff==9.3.0 "av==15.1.0" \
    einops==0.8.2 "imageio==2.38.2" pillow==13.0.0
HF_HUB_OFFLINE=1 "$VENV/bin/python" -c "import lerobot, torch, torchcodec; from lerobot.datasets.lerobot_dataset import LeRobotDataset; print('lerobot', lerobot.__version__, 'torch', torch.__version__, 'torchcodec', torchcodec.__version__)"
