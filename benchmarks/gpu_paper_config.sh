#!/usr/bin/env bash
# The paper configuration (ResNet-50 at 224 px, batch 64, bf16 autocast; budget=paper with the embedded hand model)
# on one GPU, in a few minutes: training img/s per stage through Lightning vs the plain PyTorch loop, the data
# loader's headroom over stage I's training rate, and the share of stage I's step spent waiting for data.
#
#   bash benchmarks/gpu_paper_config.sh                 # writes $OUT/performance_gpu.json (+ .md beside CPU numbers)
#   OUT=/tmp/gpu bash benchmarks/gpu_paper_config.sh --quick
#
# Extra arguments go to `python -m handpose.bench --gpu` (e.g. --quick, --only gpu.train, Hydra overrides). To put
# the numbers into docs/performance.md beside the CPU ones: copy performance_gpu.json next to
# docs/performance.json and run `python -m handpose.bench --report docs/performance.json` (or pass --docs here).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
[ -x "$PY" ] || PY=python3
OUT=${OUT:-outputs/bench/gpu-$(date +%Y%m%d-%H%M%S)}
export WANDB_MODE=${WANDB_MODE:-disabled}
"$PY" -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 'no CUDA device: this script measures the GPU configuration')"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
"$PY" -m handpose.bench --gpu --out "$OUT" "$@"
echo "GPU numbers: $OUT/performance_gpu.json"
