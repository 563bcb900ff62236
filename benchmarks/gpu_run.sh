#!/bin/bash
# Every GPU figure of issues 4 and 5 in one device call (at most about 8.5 minutes), written to
# $OUT, most important first (each step has its own time limit; each step writes one .md table
# and one .log with its progress lines, 8 files in all: the device returns no more than 8):
# run from the repository root on the GPU machine, with the wheels of ../shared/device/wheels
# copied to .whl/ (once: `printf '/.whl/\n/.site/\n' >> .git/info/exclude; mkdir -p .whl;
# cp ../shared/device/wheels/*.whl .whl/`; the device call carries `.whl`).
# `bash benchmarks/gpu_run.sh quick`: only the first two steps, smaller (about 6 minutes), for
# a device budget that is nearly spent.
# Lessons of the first GPU run (benchmarks/RESULTS.md, 2026-12-15): lock-step vmap batches of
# 10,000 take minutes (the slowest problem sets the pace), so the batch steps use the refill
# schedule and --repeats 0 (one cold run, compile subtracted), and MJX compiles ~25 s per size.
if [ "${1:-}" = quick ]; then
  QUICK=1 BT_LIMIT=200 VT_SIZES="1 1024"
else
  QUICK= BT_LIMIT=200 VT_SIZES="1 64 1024"
fi
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target .site .whl/*.whl \
  && export PYTHONPATH=$PWD/.site:$PWD PYTHONUNBUFFERED=1 || exit
OUT=${OUT:-gpu_out}; mkdir -p "$OUT"
{ nvidia-smi --query-gpu=name,memory.total --format=csv; python3 -c "import jax; print(jax.__version__, jax.devices())"; } > "$OUT/gpu.txt" 2>&1
# issue 5: problems solved per second at N = 50, float64, default options
timeout $BT_LIMIT python3 -m benchmarks.batch_throughput --device gpu --batch-sizes 10000 \
  --schedules refill --chunk-size 10000 --repeats 0 --ipopt-samples 0 --results "$OUT/bt.md" > "$OUT/bt.log" 2>&1
# issue 4: MJX rollouts of the paper plan (C mujoco.rollout was measured in the first run)
timeout 150 python3 benchmarks/verify_throughput.py --device gpu --batch-sizes $VT_SIZES \
  --rollout-batch-sizes 0 --results "$OUT/vt.md" > "$OUT/vt.log" 2>&1
[ -n "$QUICK" ] && { ls -la "$OUT"; exit 0; }
timeout 100 python3 -m benchmarks.batch_throughput --device gpu --hessian auto --batch-sizes 10000 \
  --schedules refill --chunk-size 10000 --repeats 0 --ipopt-samples 0 --no-ceilings \
  --results "$OUT/bt_auto.md" > "$OUT/bt_auto.log" 2>&1
timeout 40 python3 -m benchmarks.step_profile --device gpu --batch-sizes 1 1000 10000 --repeats 10 \
  > "$OUT/step.md" 2>/dev/null
ls -la "$OUT"
