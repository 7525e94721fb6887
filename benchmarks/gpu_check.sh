#!/usr/bin/env bash
# One-GPU check of motion-rvq, sized for under 10 minutes on one H100 (estimated), cheapest first,
# each line printed as measured and gpu_check.json rewritten after each stage: the environment;
# the bare training step, bf16 and fp32, under torch.cuda.set_sync_debug_mode("error") (FAIL at any
# host synchronisation); the seed model's throughput in bf16-mixed and fp32 with the host syncs of
# the Lightning loop counted (FAIL past the scalars' one read per log interval); bf16-mixed vs fp32
# quality on data=demo through the real motion-rvq-train (PASS within 2% of fp32's val/mpjpe_mm);
# then, with time left, the compiled bare step and the compiled bf16 fit.
# Run from anywhere with the project's environment active (a CUDA build of torch):
#   benchmarks/gpu_check.sh [--steps 2000] [--bench-steps 60] [--no-compile] [--out DIR] [overrides...]
# Options: python benchmarks/gpu_check.py --help. Exit status: 0 PASS, 1 FAIL, 2 no CUDA device.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python}
if command -v nvidia-smi >/dev/null 2>&1; then
  nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader || true
fi
exec "$PY" benchmarks/gpu_check.py "$@"
