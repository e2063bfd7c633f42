#!/usr/bin/env bash
# Source this: a CUDA 13.4 toolkit from PyPI wheels (no GPU, no driver needed) for compiling
# the `cuda` feature: nvcc/cicc for candle's kernels, headers, and the libraries cudarc links.
# Cached in $GRASPMOLMO_CUDA_ENV (default ~/.cache/graspmolmo/cuda13, ~1.4 GB); a second run
# only sets the environment. A binary built this way needs a real driver (libcuda.so.1) to start.
#   source scripts/cuda-env.sh && cargo check -p graspmolmo-model --features cuda
venv="${GRASPMOLMO_CUDA_ENV:-$HOME/.cache/graspmolmo/cuda13}"
if ! ls "$venv"/lib/python3*/site-packages/nvidia/cu13/bin/nvcc >/dev/null 2>&1; then
    echo "cuda-env: installing the CUDA 13.4 wheels into $venv ..." >&2
    # The meta package pins nvvm/crt; nvcc, the runtime and nvrtc are pinned to its 13.4 line
    # too (newer ones resolve otherwise). cccl has no 13.4 build; its 13.3 headers work.
    python3 -m venv "$venv" && "$venv/bin/pip" install --quiet --progress-bar off \
        "cuda-toolkit[nvcc,cudart,cccl,cublas,curand,nvrtc]==13.4.3" \
        "nvidia-cuda-nvcc==13.4.*" "nvidia-cuda-runtime==13.4.*" "nvidia-cuda-nvrtc==13.4.*" \
        "nvidia-nccl-cu13" || { echo "cuda-env: installing the wheels failed" >&2; return 1; }
fi
root="$(ls -d "$venv"/lib/python3*/site-packages/nvidia/cu13 | head -1)"
nccl="$(dirname "$root")/nccl"
# The wheels ship lib*.so.N only; the linker wants lib*.so. No wheel has the driver library, so
# libcuda.so is a stub with the driver API's symbols (from cuda.h), for linking only.
for lib in cudart cublas cublasLt curand nvrtc; do
    target="$(ls "$root"/lib/lib$lib.so.* 2>/dev/null | head -1)"
    [ -n "$target" ] && ln -sf "$(basename "$target")" "$root/lib/lib$lib.so"
done
[ -e "$nccl/lib/libnccl.so.2" ] && ln -sf libnccl.so.2 "$nccl/lib/libnccl.so"
if [ ! -e "$root/lib/stubs/libcuda.so" ]; then
    mkdir -p "$root/lib/stubs"
    # Every driver API name cuda.h mentions, plain and versioned (cuMemAlloc_v2, ..._ptsz).
    grep -oE '\bcu[A-Z][A-Za-z0-9_]*' "$root/include/cuda.h" | sort -u \
        | awk '{print "void " $1 "(void) {}"}' > "$root/lib/stubs/libcuda_stub.c"
    # SONAME libcuda.so.1, as the driver's: the binary then asks for the driver library by that name.
    gcc -shared -fPIC -Wl,-soname,libcuda.so.1 -o "$root/lib/stubs/libcuda.so" \
        "$root/lib/stubs/libcuda_stub.c" || { echo "cuda-env: building the driver stub failed" >&2; return 1; }
fi
export CUDA_HOME="$root" CUDA_PATH="$root" CUDA_ROOT="$root"
export PATH="$root/bin:$PATH"
export LIBRARY_PATH="$root/lib:$root/lib/stubs:$nccl/lib${LIBRARY_PATH:+:$LIBRARY_PATH}"
export NVCC_PREPEND_FLAGS="-I$nccl/include ${NVCC_PREPEND_FLAGS:-}"
# cudarc knows CUDA up to 13.4; without nvidia-smi the kernels' build needs the compute
# capability: 90 (H100/H200) by default, 80 gives PTX that newer GPUs JIT.
export CUDARC_CUDA_VERSION=13040
export CUDA_COMPUTE_CAP="${CUDA_COMPUTE_CAP:-90}"
