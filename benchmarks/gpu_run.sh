#!/bin/bash
# Every GPU figure of issues 4 and 5 in one device call (at most about 8 minutes), written to
# $OUT, most important first (each step has its own time limit; progress lines reach *.err as
# they come): run from the repository root on the GPU machine, with the wheels of
# ../shared/device/wheels copied to .whl/ (see the device notes in README "Benchmarks").
# `bash benchmarks/gpu_run.sh quick`: only the first two steps, smaller (about 4.5 minutes), for
# a device budget that is nearly spent.
if [ "${1:-}" = quick ]; then
  QUICK=1 BT_LIMIT=150 BT_SIZES="10000" VT_SIZES="1 1024" VT_ROLLOUT_SIZES="1 16"
else
  QUICK= BT_LIMIT=170 BT_SIZES="10000 1000" VT_SIZES="1 64 1024" VT_ROLLOUT_SIZES="1 16 64"
fi
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target .site .whl/*.whl \
  && export PYTHONPATH=$PWD/.site:$PWD || exit
OUT=${OUT:-gpu_out}; mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total --format=csv > "$OUT/gpu.txt" 2>&1
python3 -c "import jax; print(jax.__version__, jax.devices())" >> "$OUT/gpu.txt" 2>&1
# issue 5: problems solved per second at N = 50, float64, default options
timeout $BT_LIMIT python3 -m benchmarks.batch_throughput --device gpu --batch-sizes $BT_SIZES \
  --schedules vmap refill --chunk-size 10000 --ipopt-samples 0 --results "$OUT/bt.md" > "$OUT/bt.out" 2> "$OUT/bt.err"
# issue 4: MJX rollouts of the paper plan
timeout 100 python3 benchmarks/verify_throughput.py --device gpu --batch-sizes $VT_SIZES \
  --rollout-batch-sizes $VT_ROLLOUT_SIZES --results "$OUT/vt.md" > "$OUT/vt.out" 2> "$OUT/vt.err"
[ -n "$QUICK" ] && { ls -la "$OUT"; exit 0; }
timeout 60 python3 -m benchmarks.gpu_probe --batch-sizes 1 100 1000 10000 > "$OUT/probe.md" 2> "$OUT/probe.err"
timeout 60 python3 -m benchmarks.batch_throughput --device gpu --hessian auto --batch-sizes 10000 \
  --schedules vmap --chunk-size 10000 --ipopt-samples 0 --no-ceilings --results "$OUT/bt_auto.md" \
  > "$OUT/bt_auto.out" 2> "$OUT/bt_auto.err"
timeout 40 python3 -m benchmarks.step_profile --device gpu --batch-sizes 1 1000 10000 --repeats 10 \
  > "$OUT/step.md" 2> "$OUT/step.err"
ls -la "$OUT"
