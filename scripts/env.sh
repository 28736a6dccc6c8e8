# Source this file: it points cargo's torch-sys build at the project's venv torch and lets binaries find libtorch.
# Usage: source scripts/env.sh   (after scripts/setup.sh has created .venv)
_wog_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
export WOG_ROOT="$_wog_root"
export VIRTUAL_ENV="$_wog_root/.venv"
export PATH="$VIRTUAL_ENV/bin:$PATH"
export LIBTORCH_USE_PYTORCH=1
_torch_lib="$(ls -d "$VIRTUAL_ENV"/lib/python3*/site-packages/torch/lib 2>/dev/null | head -n1)"
if [ -z "$_torch_lib" ]; then
  echo "scripts/env.sh: no torch in $VIRTUAL_ENV; run scripts/setup.sh first" >&2
else
  export LD_LIBRARY_PATH="$_torch_lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
fi
unset _wog_root _torch_lib
