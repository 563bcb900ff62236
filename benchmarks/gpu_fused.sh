#!/bin/bash
# The fused kernel's first GPU figures (linear_solver="fused", jaxdetumble/banded_kernel.py), in
# one device call of at most about 8 minutes, most important first: step_profile of the
# solver step and the block solves at B = 1, 1000, 4000 (scan, cyclic, fused); the queue at
# B = 10,000 with the fused kernel (with the FLOP/s and bytes/s ceilings) and with the scan (the
# tail phases' first GPU figure); the queue at B = 100,000 with the fused kernel.
# Same setup as benchmarks/gpu_run.sh (wheels in .whl/, carry .whl, timeout_s 595).
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target .site .whl/*.whl \
  && export PYTHONPATH=$PWD/.site:$PWD PYTHONUNBUFFERED=1 || exit
OUT=${OUT:-gpu_out}; mkdir -p "$OUT"; LOG="$OUT/logs.txt"
{ nvidia-smi --query-gpu=name,memory.total --format=csv; python3 -c "import jax; print(jax.__version__, jax.devices())"; } > "$OUT/gpu.txt" 2>&1
bt() {  # bt LIMIT NAME SCHEDULE ARGS...: batch_throughput, B = 10000, N = 50, float64
  local limit=$1 name=$2 schedule=$3; shift 3
  echo "== $name $(date -u +%T)" >> "$LOG"
  timeout "$limit" python3 -m benchmarks.batch_throughput --device gpu --batch-sizes 10000 \
    --schedules "$schedule" --chunk-size 10000 --repeats 0 --ipopt-samples 0 "$@" \
    --results "$OUT/$name.md" >> "$LOG" 2>&1
}
echo "== step $(date -u +%T)" >> "$LOG"
timeout 130 python3 -m benchmarks.step_profile --device gpu --batch-sizes 1 1000 4000 --repeats 10 \
  --parts "solver step" "Cholesky + solve" --exclude lanes cyclic > "$OUT/step.md" 2>> "$LOG"
if grep -q "fused kernel against" "$OUT/step.md"; then
  bt 130 queue_fused queue --linear-solver fused
  bt 90 queue queue --no-ceilings
  bt 110 queue100k_fused queue --batch-sizes 100000 --chunk-size 16384 --linear-solver fused --no-ceilings
else
  echo "== the fused kernel did not run: the scan queue only" >> "$LOG"
  bt 110 queue queue --no-ceilings
fi
ls -la "$OUT"
