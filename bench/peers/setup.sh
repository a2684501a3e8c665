#!/usr/bin/env bash
# Installs the peers that bench/compare.py runs into bench/peers/.venv (optional for users,
# not part of CI): MuJoCo from PyPI (with numpy); with --torch also PyTorch and safetensors
# (PyPI's torch is the CUDA build, ~5 GB with its libraries; it runs on the CPU here).
# Re-running it is a no-op once installed.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
venv="$here/.venv"
torch=0
for arg in "$@"; do
    case "$arg" in
        --torch) torch=1 ;;
        *) echo "setup.sh: unknown argument $arg (expected --torch)" >&2; exit 2 ;;
    esac
done
if [ ! -x "$venv/bin/python" ]; then
    python3 -m venv "$venv"
fi
pip=("$venv/bin/python" -m pip install --quiet --disable-pip-version-check)
"${pip[@]}" "mujoco==4.1.0"
"$venv/bin/python" -c "import mujoco; print('bench/peers/.venv: mujoco', mujoco.__version__)"
if [ "$torch" = 1 ]; then
    "${pip[@]}" "torch==2.15.0" "safetensors==0.8.0"
    "$venv/bin/python" -c "import torch, safetensors; print('bench/peers/.venv: torch', torch.__version__, '/ safetensors', safetensors.__version__)"
fi
