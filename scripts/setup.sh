#!/usr/bin/env bash
# Set up a fresh machine: a virtual environment in .venv with the project and its test tools.
# Idempotent; torch is held at the CPU build by constraints.txt so nothing can pull a CUDA build.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
    "$PYTHON" -m venv .venv
fi
pip_args=(--disable-pip-version-check -q -c constraints.txt)
# Where this machine keeps wheels on disk (the CPU torch build), use them.
if [ -d /opt/wheels ]; then pip_args+=(--find-links /opt/wheels); fi
.venv/bin/python -m pip install "${pip_args[@]}" -e '.[test]'
.venv/bin/python - <<'PY'
import torch, curvvae
print(f"curvvae {curvvae.__version__} ready (torch {torch.__version__})")
PY
