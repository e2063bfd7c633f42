#!/usr/bin/env bash
# For a machine with an NVIDIA GPU and its driver: the parity tests on CUDA (the tiny Molmo's
# logits and greedy tokens, the training step's loss, gradients and AdamW step, the pointer
# fixture's answer through the CLI), then the training-step benchmark; with two or more GPUs, a
# 2-rank NCCL run whose losses must equal a 1-process run's within 1e-6. Under 5 minutes once
# built. Uses the system toolkit when nvcc is on PATH, else the PyPI wheels (scripts/cuda-env.sh).
#   scripts/gpu-check.sh
set -euo pipefail
cd "$(dirname "$0")/.."
if ! command -v nvidia-smi >/dev/null 2>&1 || ! nvidia-smi -L >/dev/null 2>&1; then
    echo "gpu-check: no NVIDIA GPU or driver here (nvidia-smi fails); use scripts/cuda-check.sh" >&2
    exit 2
fi
gpus=$(nvidia-smi -L | wc -l)
export CUDA_COMPUTE_CAP="${CUDA_COMPUTE_CAP:-$(nvidia-smi --query-gpu=compute_cap --format=csv,noheader | head -1 | tr -d .)}"
if ! command -v nvcc >/dev/null 2>&1; then
    # shellcheck source=scripts/cuda-env.sh
    source scripts/cuda-env.sh
    set -euo pipefail
    # At run time: the wheels' libraries, and the driver's own libcuda.so.1 (never the stub).
    export LD_LIBRARY_PATH="$CUDA_HOME/lib:$(dirname "$CUDA_HOME")/nccl/lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
fi
nvidia-smi -L
export GRASPMOLMO_TEST_DEVICE=cuda
t0=$(date +%s)
cargo test --locked -p graspmolmo-model --features graspmolmo-model/cuda --test integration molmo_parity::
cargo test --locked -p graspmolmo-train --features nccl --test integration parity::
# The CLI picks the GPU by itself (a cuda build's default device): the pointer fixture's answer.
cargo test --locked -p graspmolmo-infer --features graspmolmo-model/cuda --test integration predict::
cargo run --locked --release -p graspmolmo-train --features cuda --example bench_step -- tiny 3
if [ "$gpus" -ge 2 ]; then
    out="$(mktemp -d)"
    ex="$PWD/train/examples"
    for run in one two; do
        # The learning-check config with absolute paths, its output under $out.
        sed -e "s|\"\\.\\./\\.\\./|\"$PWD/|" -e "s|\"pointing/|\"$ex/pointing/|" \
            -e "s|^out = .*|out = \"$out/$run\"|" "$ex/pointing.toml" > "$out/$run.toml"
    done
    bin=target/debug/graspmolmo-train
    cargo build --locked -p graspmolmo-train --features nccl --bin graspmolmo-train
    "$bin" --config "$out/one.toml" --max-steps 3 --quiet
    for r in 0 1; do
        RANK=$r LOCAL_RANK=$r WORLD_SIZE=2 MASTER_ADDR=127.0.0.1 MASTER_PORT=29540 \
            "$bin" --config "$out/two.toml" --max-steps 3 --quiet &
    done
    wait
    python3 - "$out" <<'PY'
import json, sys
rows = lambda p: [json.loads(l)["total_loss"] for l in open(p) if "total_loss" in l]
one, two = rows(sys.argv[1] + "/one/metrics.jsonl"), rows(sys.argv[1] + "/two/metrics.jsonl")
assert len(one) == len(two) > 0, (one, two)
for a, b in zip(one, two):
    assert abs(a - b) <= 1e-6 * abs(a), (a, b)
print("gpu-check: 2 NCCL ranks give the 1-process losses", two)
PY
fi
echo "gpu-check: ok in $(( $(date +%s) - t0 )) s on $gpus GPU(s)"
