#!/usr/bin/env bash
# The PyTorch reference's environment for bench/reference/side_by_side.py, from PyPI (the
# versions the golden fixtures were made with). A benchmark tool only; nothing at run time.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
venv="${REFERENCE_VENV:-$here/.venv}"
python3 -m venv "$venv"
"$venv/bin/pip" install -q torch==2.7.1 transformers==4.52.4 einops pillow safetensors numpy
echo "reference environment in $venv"
