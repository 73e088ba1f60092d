#!/usr/bin/env bash
# Fresh machine -> ready environment in ./.venv (idempotent: a second run installs nothing new).
# torch is pinned to the CPU build first: an unpinned torch would pull a multi-GB CUDA build.
# On a GPU machine install the matching CUDA torch into .venv first; this script keeps it.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
if ! .venv/bin/python -c "import torch" >/dev/null 2>&1; then
  .venv/bin/pip install --quiet "torch==${IGG_TORCH_VERSION:-2.13.0}"
fi
.venv/bin/pip install --quiet -e ".[all]"
# the Jupyter kernel of this venv, for `jupyter lab` on tutorials/ (rewritten in place on every run)
.venv/bin/python -m ipykernel install --sys-prefix --name monai-igg --display-name "monai-igg (.venv)" >/dev/null
.venv/bin/python -c "import torch, monai, monai_igg; print(f'monai-igg {monai_igg.__version__}: torch {torch.__version__}, monai {monai.__version__}')"
