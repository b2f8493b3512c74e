#!/usr/bin/env bash
# Both envs in one device call under a global deadline: per env, paper presets of GrBAL and MB
# (each training loop limited to BUDGET seconds), then GrBAL, MB and MB+DE evaluated on the env's
# test tasks. Each step's timeout is cut to the time left, so partial results still come back.
# Usage: [ENVS="hc_disabled ant_crippled"] bash experiments/gpu_all.sh BUDGET_S DEADLINE_S [overrides...]
set -uo pipefail
BUDGET=$1; DEADLINE=$2; shift 2
OUTDIR=${OUT:-runs/gpu}; mkdir -p "$OUTDIR"
export PYTHONUNBUFFERED=1 GRALB_JAX_CACHE=/tmp/jax_cache XLA_PYTHON_CLIENT_PREALLOCATE=false
START=$(date +%s)
left() { echo $(( DEADLINE - ($(date +%s) - START) )); }
cap() { local l; l=$(left); [ "$l" -lt "$1" ] && echo "$l" || echo "$1"; }
python3 -c "import jax, mujoco, flax, optax; print('devices', jax.devices(), 'jax', jax.__version__, 'mujoco', mujoco.__version__, 'flax', flax.__version__, 'optax', optax.__version__)"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
for ENVNAME in ${ENVS:-hc_disabled ant_crippled}; do
  for ALGO in grbal mb; do
    WD=runs/gpu/${ENVNAME}_${ALGO}; rm -rf "$WD"
    T=$(cap $((BUDGET + 150))); [ "$T" -le 5 ] && break 2
    echo "== train $ENVNAME $ALGO (timeout $T s)"
    timeout "$T" python3 -m gralb_jax.train --env "$ENVNAME" --algo $ALGO --preset paper --workdir "$WD" \
      --no-progress --no-eval --time-budget "$BUDGET" split_timing=true "$@" 2>&1 | grep -v -i warp | tail -12
    cp "$WD/metrics.jsonl" "$OUTDIR/${ENVNAME}_${ALGO}_metrics.jsonl" 2>/dev/null
  done
  for SPEC in grbal:grbal mb:mb mb:mbde; do
    SRC=${SPEC%%:*}; AS=${SPEC##*:}
    T=$(cap 150); [ "$T" -le 5 ] && break 2
    echo "== eval $ENVNAME $AS (timeout $T s)"
    timeout "$T" python3 -m gralb_jax.eval --checkpoint runs/gpu/${ENVNAME}_${SRC} --algo $AS --episodes 2 \
      --out "$OUTDIR/${ENVNAME}_${AS}_eval.json" 2>&1 | grep -v -i warp | tail -6
  done
done
echo "total $(( $(date +%s) - START )) s"
