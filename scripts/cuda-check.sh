#!/usr/bin/env bash
# Compile-checks the `cuda` feature on a machine without a GPU: the model (with candle's CUDA
# quantized kernels, compiled by nvcc for CUDA_COMPUTE_CAP), the predictor and CLI, the trainer,
# then links the `graspmolmo` binary against the toolkit's libraries and a driver stub.
# Toolkit from PyPI wheels (scripts/cuda-env.sh, cached). Cold: ~7 min on 2 cores for the kernels.
#   scripts/cuda-check.sh      # CUDA_COMPUTE_CAP=80 scripts/cuda-check.sh for PTX that newer GPUs JIT
set -euo pipefail
cd "$(dirname "$0")/.."
# shellcheck source=scripts/cuda-env.sh
source scripts/cuda-env.sh
set -euo pipefail
cargo check -p graspmolmo-model -p graspmolmo-infer --all-targets --features graspmolmo-model/cuda
cargo check -p graspmolmo-train --all-targets --features cuda
cargo build -p graspmolmo-infer --features cuda --bin graspmolmo
ldd target/debug/graspmolmo | grep -E "libcuda|libcublas|libcurand|libnvrtc" || true
echo "cuda-check: ok (compiled and linked; running needs a GPU and its driver's libcuda.so.1)"
