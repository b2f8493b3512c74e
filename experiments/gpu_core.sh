#!/usr/bin/env bash
# Real runs for the core pipeline on a GPU: paper presets of GrBAL and MB on one env (MB+DE is
# the MB checkpoint evaluated with the test-time DE step), then evaluation on the env's test tasks.
# Usage (on the GPU machine, wheels carried in .whl):
#   bash experiments/gpu_core.sh ENV TRAIN_BUDGET_S [overrides...]
# Writes metrics and eval tables to $OUT (or runs/gpu).
set -uo pipefail
ENVNAME=$1; BUDGET=$2; shift 2
OUTDIR=${OUT:-runs/gpu}
export PYTHONUNBUFFERED=1 GRALB_JAX_CACHE=/tmp/jax_cache XLA_PYTHON_CLIENT_PREALLOCATE=false
python3 -c "import jax, mujoco, flax, optax; print('devices', jax.devices(), 'jax', jax.__version__, 'mujoco', mujoco.__version__, 'flax', flax.__version__, 'optax', optax.__version__)"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
for ALGO in grbal mb; do
  WD=runs/gpu/${ENVNAME}_${ALGO}
  rm -rf "$WD"
  timeout $((BUDGET+170)) python3 -m gralb_jax.train --env "$ENVNAME" --algo $ALGO --preset paper --workdir "$WD" \
    --no-progress --no-eval --time-budget "$BUDGET" split_timing=true "$@" 2>&1 | grep -v -i warp | tail -25
  cp "$WD/metrics.jsonl" "$OUTDIR/${ENVNAME}_${ALGO}_metrics.jsonl" 2>/dev/null
done
for SPEC in grbal:grbal mb:mb mb:mbde; do
  SRC=${SPEC%%:*}; AS=${SPEC##*:}
  timeout 170 python3 -m gralb_jax.eval --checkpoint runs/gpu/${ENVNAME}_${SRC} --algo $AS \
    --out "$OUTDIR/${ENVNAME}_${AS}_eval.json" 2>&1 | grep -v -i warp | tail -8
done
