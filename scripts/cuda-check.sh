#!/usr/bin/env bash
# Compile-checks the GPU features on a machine without a GPU: every library and binary of the
# workspace with `cuda` (candle's CUDA kernels, quantized ones included, compiled by nvcc for
# CUDA_COMPUTE_CAP) and the trainer's `nccl` (cudarc's NCCL bindings); then, unless --no-link,
# links the `graspmolmo` and `graspmolmo-train` binaries against the toolkit's libraries, NCCL
# and a driver stub. Toolkit from PyPI wheels (scripts/cuda-env.sh, cached). `.ci/run` runs it
# with --no-link through scripts/test.sh, beside the tests (cold on 2 cores: ~12 min of CPU, about
# half of it nvcc on candle's kernels; a minute or two once the target folder has them; a link
# build compiles the workspace once more).
#   scripts/cuda-check.sh [--no-link]   # CUDA_COMPUTE_CAP=80 ... for PTX that newer GPUs JIT
set -euo pipefail
cd "$(dirname "$0")/.."
# shellcheck source=scripts/cuda-env.sh
source scripts/cuda-env.sh
set -euo pipefail
# Its own target folder beside the toolkit cache: the kernels' nvcc build (most of a cold check)
# is kept between runs and clones on this machine, and the CPU build's target/ is left alone.
# With --no-link a caller that names CARGO_TARGET_DIR (CI: the cached folder of the test build)
# shares it: the proc macros and build scripts of that build are reused, and the nvcc output is
# kept there.
#
# --no-link (the compile check) compiles candle's kernels with NVVM at -O1 (`-Xcicc -O1`): the
# front end, the template instantiations, NVVM and ptxas all run, so a kernel that does not build
# with this toolkit still fails, but nvcc takes half the time (2-core EPYC: `mmq_instance_q8_0.cu`
# 39 s -> 21 s, `quantized.cu` to PTX 24 s -> 4 s; -O0 is no check: cicc cannot lower the dp4a
# intrinsics of `quantized.cu` without optimisation). Kernels built that way are never linked: a
# linked build (no --no-link) compiles them as candle does, in its own target folder, since cargo
# does not rebuild a build script's output when only NVCC_APPEND_FLAGS changes.
if [ "${1:-}" = "--no-link" ]; then
    export NVCC_APPEND_FLAGS="-Xcicc -O1${NVCC_APPEND_FLAGS:+ $NVCC_APPEND_FLAGS}"
    export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-${GRASPMOLMO_CUDA_TARGET:-$venv/target}-check}"
else
    export CARGO_TARGET_DIR="${GRASPMOLMO_CUDA_TARGET:-$venv/target}"
fi
# candle-kernels' build script (cudaforge) runs nvcc on half the cores by default: one on a
# 2-core machine, 532 s for its kernels there; all cores halve that.
export CUDAFORGE_THREADS="${CUDAFORGE_THREADS:-$(nproc)}"
# The libraries, binaries and examples: the tests and dev-dependencies hold no GPU code (they
# run on the CPU; `--all-targets` would check every library a second time in test mode). The
# examples are here because scripts/test.sh does not build them.
cargo check --locked --workspace --lib --bins --examples \
    --features graspmolmo-model/cuda,graspmolmo-train/nccl
if [ "${1:-}" = "--no-link" ]; then
    echo "cuda-check: ok (cuda and nccl compiled; not linked)"
    exit 0
fi
cargo build --locked -p graspmolmo-infer --features graspmolmo-model/cuda --bin graspmolmo
cargo build --locked -p graspmolmo-train --features nccl --bin graspmolmo-train
for bin in graspmolmo graspmolmo-train; do
    ldd "$CARGO_TARGET_DIR/debug/$bin" | grep -E "libcuda|libcublas|libcurand|libnvrtc|libnccl" || true
done
echo "cuda-check: ok (compiled and linked; running needs a GPU and its driver's libcuda.so.1)"
