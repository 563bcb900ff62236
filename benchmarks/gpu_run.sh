#!/bin/bash
# Every GPU figure of issues 4 and 5 in one device call (at most about 8 minutes), written to
# $OUT, most important first (each step has its own time limit; progress lines reach *.err as
# they come): run from the repository root on the GPU machine, with the wheels of
# ../shared/device/wheels copied to .whl/ (see the device notes in README "Benchmarks").
# `bash benchmarks/gpu_run.sh quick`: only the first two steps, smaller (about 4.5 minutes), for
# a device budget that is nearly spent.
QUICK=$([ "${1:-}" = quick ] && echo 1)
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target .site .whl/*.whl \
  && export PYTHONPATH=$PWD/.site:$PWD || exit
OUT=${OUT:-gpu_out}; mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total --format=csv > "$OUT/gpu.txt" 2>&1
python3 -c "import jax; print(jax.__version__, jax.devices())" >> "$OUT/gpu.txt" 2>&1
# issue 5: problems solved per second at N = 50, float64, default options
timeout $([ -n "$QUICK" ] && echo 150 || echo 170) python3 -m benchmarks.batch_throughput --device gpu \
  --batch-sizes 10000 $([ -n "$QUICK" ] || echo 1000) \
  --schedules vmap refill --chunk-size 10000 --ipopt-samples 0 --results "$OUT/bt.md" > "$OUT/bt.out" 2> "$OUT/bt.err"
# issue 4: MJX rollouts of the paper plan
timeout 100 python3 benchmarks/verify_throughput.py --device gpu --batch-sizes 1 $([ -n "$QUICK" ] || echo 64) 1024 \
  --rollout-batch-sizes 1 16 $([ -n "$QUICK" ] || echo 64) --results "$OUT/vt.md" > "$OUT/vt.out" 2> "$OUT/vt.err"
[ -n "$QUICK" ] && { ls -la "$OUT"; exit 0; }
timeout 60 python3 -m benchmarks.gpu_probe --batch-sizes 1 100 1000 10000 > "$OUT/probe.md" 2> "$OUT/probe.err"
timeout 60 python3 -m benchmarks.batch_throughput --device gpu --hessian auto --batch-sizes 10000 \
  --schedules vmap --chunk-size 10000 --ipopt-samples 0 --no-ceilings --results "$OUT/bt_auto.md" \
  > "$OUT/bt_auto.out" 2> "$OUT/bt_auto.err"
timeout 40 python3 -m benchmarks.step_profile --device gpu --batch-sizes 1 1000 10000 --repeats 10 \
  > "$OUT/step.md" 2> "$OUT/step.err"
ls -la "$OUT"
