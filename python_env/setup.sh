#!/usr/bin/env bash
# Creates the worker's virtual environment in python_env/.venv from the pinned requirements.
# Usage: bash python_env/setup.sh   (PYTHON=python3.11 to choose the interpreter)
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
py="${PYTHON:-python3}"
if [ ! -x "$here/.venv/bin/python" ]; then
  echo "python_env: creating $here/.venv with $($py --version 2>&1)" >&2
  "$py" -m venv "$here/.venv"
fi
"$here/.venv/bin/python" -m pip install -q --disable-pip-version-check -r "$here/requirements.txt"
"$here/.venv/bin/python" -c "import mujoco, mujoco.batch; print('python_env: mujoco', mujoco.__version__, 'ready')" >&2
