#!/usr/bin/env bash
# Every GPU run in one device call, under a global deadline, most important first; each step's
# timeout is cut to the time left and every result is copied to $OUT as it lands.
# Per env (ENVS, default both), in turn:
#   1. paper presets of GrBAL and MB, collection and meta-training timed apart (split_timing):
#      `ITERS` iterations, or with TIME_BUDGET=S the preset's iterations until S seconds of training
#   2. GrBAL, MB and MB+DE (the MB checkpoint with the test-time DE step) on the env's test tasks
#   3. the precision study (TF32, bf16) on the GrBAL checkpoint, with returns on tasks PRECISION_TASKS
# then 4. physics throughput at batch 1 / 1024 / 8192, ours vs brax MJX vs C MuJoCo (PHYSICS_ENVS).
# BENCH=S first runs `make bench`'s planner, meta-step and iteration parts (paper size) for at most S s.
# PRESET and SIZE (default paper) let the whole script run at tiny size on a CPU to check it.
# Usage (on the GPU machine, wheels carried in .whl):
#   [ENVS=...] [TIME_BUDGET=S] [BENCH=S] [PHYSICS_ENVS=a,b] bash experiments/gpu_session.sh DEADLINE_S [ITERS] [EVAL_EPISODES]
set -uo pipefail
DEADLINE=$1; ITERS=${2:-2}; EPISODES=${3:-1}
OUTDIR=${OUT:-runs/gpu}; mkdir -p "$OUTDIR"
export PYTHONUNBUFFERED=1 GRALB_JAX_CACHE=/tmp/jax_cache XLA_PYTHON_CLIENT_PREALLOCATE=false
START=$(date +%s)
left() { echo $(( DEADLINE - ($(date +%s) - START) )); }
cap() { local l; l=$(left); [ "$l" -lt "$1" ] && echo "$l" || echo "$1"; }
python3 -c "import jax, mujoco, flax, optax; print('devices', jax.devices(), 'jax', jax.__version__, 'mujoco', mujoco.__version__)"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
if [ -n "${BENCH:-}" ]; then
  echo "== bench planner,meta,iteration (timeout $(cap "$BENCH") s)"
  timeout "$(cap "$BENCH")" python3 -m benchmarks.run --size "${SIZE:-paper}" --only planner,meta,iteration \
    --out "$OUTDIR/bench_paper.json" 2>&1 | grep -v -i "warp\|settotalmass\|compile()" | tail -30
fi
for ENVNAME in ${ENVS:-hc_disabled ant_crippled}; do
  for ALGO in grbal mb; do
    WD=runs/gpu/${ENVNAME}_${ALGO}; rm -rf "$WD"
    T=$(cap $(( ${TIME_BUDGET:-0} + 200 ))); [ "$T" -le 5 ] && break 2
    echo "== train $ENVNAME $ALGO ${PRESET:-paper} (timeout $T s)"
    if [ -n "${TIME_BUDGET:-}" ]; then LENGTH=(--time-budget "$TIME_BUDGET"); else LENGTH=(num_iterations=$ITERS); fi
    timeout "$T" python3 -m gralb_jax.train --env "$ENVNAME" --algo $ALGO --preset "${PRESET:-paper}" --workdir "$WD" \
      --no-progress --no-eval split_timing=true "${LENGTH[@]}" 2>&1 | grep -v -i "warp\|settotalmass\|compile()" | tail -6
    cp "$WD/metrics.jsonl" "$OUTDIR/${ENVNAME}_${ALGO}_metrics.jsonl" 2>/dev/null
  done
  for SPEC in grbal:grbal mb:mb mb:mbde; do
    SRC=${SPEC%%:*}; AS=${SPEC##*:}
    T=$(cap 120); [ "$T" -le 5 ] && break 2
    [ -d runs/gpu/${ENVNAME}_${SRC}/checkpoints ] || continue
    echo "== eval $ENVNAME $AS (timeout $T s)"
    timeout "$T" python3 -m gralb_jax.eval --checkpoint runs/gpu/${ENVNAME}_${SRC} --algo $AS --episodes $EPISODES \
      --out "$OUTDIR/${ENVNAME}_${AS}_eval.json" 2>&1 | grep -v -i "warp\|settotalmass\|compile()" | tail -6
  done
  T=$(cap 150)
  if [ "$T" -gt 30 ] && [ -d runs/gpu/${ENVNAME}_grbal/checkpoints ]; then
    echo "== precision study $ENVNAME grbal (timeout $T s)"
    timeout "$T" python3 -m benchmarks.precision --checkpoint runs/gpu/${ENVNAME}_grbal --tasks "${PRECISION_TASKS:-b}" --variants "${PRECISION_VARIANTS:-highest,default,bf16,bf16pass,tf32}" \
      --out "$OUTDIR/${ENVNAME}_precision.json" 2>&1 | grep -v -i "warp\|settotalmass\|compile()" | tail -9
  fi
done
T=$(left)
if [ "$T" -gt 30 ]; then
  echo "== physics bench (timeout $T s)"
  timeout "$T" python3 -m benchmarks.run --size "${SIZE:-paper}" --only physics --out "$OUTDIR/physics_paper.json" \
    --physics-envs "${PHYSICS_ENVS:-hc_disabled,ant_crippled,hc_slope,hc_pier,arm_force}" 2>&1 \
    | grep -v -i "warp\|settotalmass\|compile()" | tail -30
fi
echo "total $(( $(date +%s) - START )) s"
