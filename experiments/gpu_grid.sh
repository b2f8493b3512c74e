#!/usr/bin/env bash
# Issue 45's GPU work in one device call of under ten minutes, in its order, under a global deadline: each
# step's timeout is cut to the time left, and whatever finished is packed into $OUT/00_grid.tgz (one archive:
# the device returns at most 8 files). A cell that does not finish inside the call is lost (the machine goes
# back bare), so STEPS names only what fits; the seed batch comes first so later cells are sized from it.
#   SEED_BATCH=1   python -m benchmarks.seed_batch --env hc_disabled --algo grbal --preset "${PRESET:-paper}" --seeds 1,5 --iterations 3
#   CELLS="env:algos ..."   python -m experiments.reproduce --preset paper --seeds ${SEEDS:-5} --envs env --algos algos,
#                  one cell at a time (e.g. CELLS="hc_disabled:grbal hc_disabled:mb"), then make figures
# PRESET (default paper) runs it at tiny size on a CPU to check it.
# Usage (on the GPU machine, wheels carried in .whl):  [SEED_BATCH=1] [CELLS=...] [SEEDS=N] [PRESET=...] bash experiments/gpu_grid.sh DEADLINE_S
set -uo pipefail
DEADLINE=$1
OUTDIR=${OUT:-runs/gpu_grid}; mkdir -p "$OUTDIR"
export PYTHONUNBUFFERED=1 GRALB_JAX_CACHE=/tmp/jax_cache XLA_PYTHON_CLIENT_PREALLOCATE=false
START=$(date +%s)
left() { echo $(( DEADLINE - ($(date +%s) - START) )); }
cap() { local l; l=$(( $(left) - 20 )); [ "$l" -lt "$1" ] && echo "$l" || echo "$1"; }  # 20 s kept for packing
quiet() { grep -v -i "warp\|settotalmass\|compile()"; }
python3 -c "import jax, mujoco; print('devices', jax.devices(), 'jax', jax.__version__, 'mujoco', mujoco.__version__)"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
if [ -n "${SEED_BATCH:-}" ]; then
  echo "== $(( $(date +%s) - START )) s: seed batch (timeout $(cap 240) s)"
  timeout "$(cap 240)" python3 -m benchmarks.seed_batch --env hc_disabled --algo grbal --preset "${PRESET:-paper}" --seeds 1,5 \
    --iterations 3 --out "$OUTDIR/seed_batch.json" 2>&1 | quiet | tail -20
fi
for SPEC in ${CELLS:-}; do
  ENVNAME=${SPEC%%:*}; ALGOS=${SPEC##*:}
  T=$(cap 600); [ "$T" -le 30 ] && { echo "== no time left for $SPEC"; break; }
  echo "== $(( $(date +%s) - START )) s: reproduce ${PRESET:-paper} $ENVNAME $ALGOS, ${SEEDS:-5} seeds (timeout $T s)"
  timeout "$T" python3 -m experiments.reproduce --preset "${PRESET:-paper}" --seeds "${SEEDS:-5}" --envs "$ENVNAME" --algos "$ALGOS" \
    --jobs 1 --no-progress --out "results/${PRESET:-paper}" 2>&1 | quiet | tail -12
done
if ls results/${PRESET:-paper}/*.json >/dev/null 2>&1; then
  timeout "$(cap 60)" python3 -m experiments.figures results/${PRESET:-paper} 2>&1 | quiet | tail -5
fi
tar czf "$OUTDIR/00_grid.tgz" $(ls results/${PRESET:-paper}/*.json results/${PRESET:-paper}/*.png results/${PRESET:-paper}/README.md 2>/dev/null) \
  $(ls "$OUTDIR"/*.json 2>/dev/null) $(ls results/${PRESET:-paper}/runs/*/metrics.jsonl 2>/dev/null) 2>/dev/null
ls -la "$OUTDIR"
