#!/usr/bin/env bash
# The GPU check, one command, for the day a GPU is lent (under 10 minutes on one GPU):
#
#     bash benchmarks/device_check.sh            # from the repository root or anywhere
#
# It needs only this repository and the package registries: it makes a virtual environment
# (reusing a CUDA torch the system Python already has), installs the project as the README
# says, and prints, section by section:
#   1. torch / CUDA / device facts;
#   2. the CUDA-only tests (pytest -m cuda: bf16/fp16, TF32, fused SDPA, pinned memory,
#      --compile, NCCL over the local GPUs);
#   3. bench_xdg.py, DA3-Base @ 560, engine fp32 and bf16 (and compiled): ms/pair, TFLOP/s,
#      % of the measured GEMM roofline and of the device's bf16 peak, against <= 3.2 ms/pair;
#   4. bf16 against fp32 |dp| and flipped decisions on the GPU (bf16_accuracy.py);
#   5. torchrun scaling over all local GPUs (bench_distributed.py).
# A failing section is reported and the next one runs; the exit status is non-zero if any
# failed. Each section has its own time limit (seconds, overridable by environment).
set -uo pipefail

cd "$(dirname "${BASH_SOURCE[0]}")/.." || exit 2
VENV=${VENV:-.venv-device}
TORCH_VERSION=${TORCH_VERSION:-2.13.0}
START=$SECONDS
FAILED=()

section() { printf '\n===== %s  [t=%ds]\n' "$1" "$((SECONDS - START))"; }
run_step() {  # run_step NAME LIMIT_SECONDS COMMAND...
    local name=$1 limit=$2
    shift 2
    if ! timeout --signal=INT --kill-after=30 "$limit" "$@"; then
        echo "!!!!! $name FAILED or timed out (limit ${limit}s)"
        FAILED+=("$name")
    fi
}
has_cuda_torch() {
    "$1" -c 'import sys, torch; sys.exit(0 if torch.cuda.is_available() else 1)' 2>/dev/null
}

section "install"
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=index,name,memory.total,driver_version \
    --format=csv
if [ ! -x "$VENV/bin/python" ]; then
    python3 -m venv --system-site-packages "$VENV" || exit 2
fi
PY="$VENV/bin/python"
"$PY" -m pip install -q --upgrade pip
if ! has_cuda_torch "$PY"; then
    # PyPI's Linux torch wheel is a CUDA build; the PyTorch indexes are the fallback (e.g. when
    # a local find-links or an older driver gets a CPU-only or mismatched wheel).
    "$PY" -m pip install -q "torch==$TORCH_VERSION" || true
    for cuda in cu130 cu128 cu126; do
        has_cuda_torch "$PY" && break
        "$PY" -m pip install -q --force-reinstall "torch==$TORCH_VERSION" \
            --index-url "https://download.pytorch.org/whl/$cuda" || true
    done
fi
"$PY" -m pip install -q -e '.[test]' || exit 2
if ! has_cuda_torch "$PY"; then
    echo "no CUDA device visible to torch: nothing to check"
    exit 2
fi
GPUS=$("$PY" -c 'import torch; print(torch.cuda.device_count())')

section "1. torch, CUDA and the devices"
"$PY" - <<'EOF'
import torch
print(f"torch {torch.__version__}, CUDA {torch.version.cuda}, cuDNN {torch.backends.cudnn.version()}")
nccl = torch.cuda.nccl.version()
nccl = ".".join(map(str, nccl)) if isinstance(nccl, tuple) else nccl
print(f"NCCL {nccl}, {torch.cuda.device_count()} GPU(s)")
for i in range(torch.cuda.device_count()):
    p = torch.cuda.get_device_properties(i)
    print(f"  cuda:{i} {p.name}, capability {p.major}.{p.minor}, {p.total_memory / 2**30:.1f} GiB,"
          f" {p.multi_processor_count} SMs, bf16 {torch.cuda.is_bf16_supported()}")
print("flash SDPA", torch.backends.cuda.flash_sdp_enabled(),
      "mem-efficient SDPA", torch.backends.cuda.mem_efficient_sdp_enabled())
EOF

section "2. CUDA-only tests (pytest -m cuda)"
run_step "cuda tests" "${LIMIT_TESTS:-150}" "$PY" -m pytest -m cuda -q -rs tests/engine/test_cuda.py

section "3. bench_xdg.py: DA3-Base @ 560, target <= 3.2 ms/pair (H100)"
run_step "bench_xdg" "${LIMIT_BENCH:-210}" "$PY" benchmarks/bench_xdg.py --device cuda \
    --configs base@560 --images 64 --degree 10 --naive-pairs 4 --dtypes fp32 bf16 --compile \
    --target-ms 3.2

section "4. bf16 against fp32 on the GPU (|dp|, flipped decisions at tau 0.8)"
run_step "bf16 accuracy" "${LIMIT_ACCURACY:-90}" "$PY" benchmarks/bf16_accuracy.py --device cuda \
    --images 16 --resolutions 280 560

section "5. torchrun scaling over the $GPUS local GPU(s)"
WORKERS=$(seq 1 "$GPUS" | awk '$1 == 1 || $1 == 2 || $1 % 2 == 0' | tr '\n' ' ')
# shellcheck disable=SC2086  # WORKERS is a list of numbers
run_step "torchrun scaling" "${LIMIT_SCALING:-90}" "$PY" benchmarks/bench_distributed.py \
    --workers $WORKERS --backbone base --resolution 560 --images 48 --degree 20

section "done"
if [ ${#FAILED[@]} -gt 0 ]; then
    echo "failed: ${FAILED[*]}"
    exit 1
fi
echo "every section passed"
