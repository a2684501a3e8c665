#!/usr/bin/env bash
# Installs the peers that bench/compare.py runs into bench/peers/.venv (optional for users,
# not part of CI): MuJoCo from PyPI (with numpy). Re-running it is a no-op once installed.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
venv="$here/.venv"
if [ ! -x "$venv/bin/python" ]; then
    python3 -m venv "$venv"
fi
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check "mujoco==4.1.0"
"$venv/bin/python" -c "import mujoco; print('bench/peers/.venv: mujoco', mujoco.__version__)"
