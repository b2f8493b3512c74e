#!/usr/bin/env bash
# One device call of `experiments.gpu_plan`'s plan, under a global deadline: its parts (one reproduce program
# each: a cell's seeds seed..seed+n-1) in order. A part starts only if its estimate fits the time left, and its
# timeout is the time left, so the call ends with whole results files; whatever finished is packed into
# $OUT/00_grid.tgz (one archive: the device returns at most 8 files). Locally, then:
#   tar xzf 00_grid.tgz && python -m experiments.merge results/paper results/paper/seeds/*
#   mkdir -p .gpu_cache && tar xzf 01_cache.tgz -C .gpu_cache    (and carry ".gpu_cache" into the next call)
#   PARTS="env__cell:seed:n:estimate_s ..."   (python -m experiments.gpu_plan ... --command K writes it)
#   COMPILE_COST="env:algo:S ..."   first, python -m benchmarks.compile_cost --compile per item (the per-program
#                  compile seconds at $PRESET; these compiles land in the cache the parts then read)
#   SEED_BATCH=1   first, python -m benchmarks.seed_batch --env hc_disabled --algo grbal --seeds 1,5 --iterations 3
#   SCALING=1,2,4   first, python -m benchmarks.scaling --processes 1,2,4 (one distributed run per count, a GPU
#                  per process; SCALING_ENVS, default hc_disabled; GPUS_PER_PROCESS, default 1, 0 = CPU devices)
#   DIST_TRAIN="env:algo:iterations ..."   first, that training over every GPU of the machine, a process per GPU
#                  (python -m gralb_jax.launch), its metrics and console kept
# PRESET (default paper) runs it at tiny size on a CPU to check it.
# Usage (on the GPU machine, wheels carried in .whl):  [PARTS=...] [COMPILE_COST=...] [SEED_BATCH=1] [SCALING=...] [DIST_TRAIN=...] [PRESET=...] bash experiments/gpu_grid.sh DEADLINE_S
set -uo pipefail
DEADLINE=$1; PRESET=${PRESET:-paper}
OUTDIR=${OUT:-runs/gpu_grid}; mkdir -p "$OUTDIR"
RESULTS=results/$PRESET/seeds; mkdir -p "$RESULTS"
# The compilation cache: .gpu_cache/ where an earlier call's cache was unpacked and carried in (carry
# ".gpu_cache"; it only hits on the same card kind, XLA flags and code), else a fresh one. It goes back in
# $OUT/01_cache.tgz (a few MB: 2.9 MB after a paper MB run).
[ -d .gpu_cache ] && DEFAULT_CACHE=$PWD/.gpu_cache || DEFAULT_CACHE=/tmp/jax_cache
export PYTHONUNBUFFERED=1 GRALB_JAX_CACHE=${GRALB_JAX_CACHE:-$DEFAULT_CACHE} XLA_PYTHON_CLIENT_PREALLOCATE=false
START=$(date +%s)
left() { echo $(( DEADLINE - ($(date +%s) - START) )); }
cap() { local l; l=$(( $(left) - 15 )); [ "$l" -lt "$1" ] && echo "$l" || echo "$1"; }  # 15 s kept for packing
quiet() { grep -v -i "warp\|settotalmass\|compile()"; }
python3 -c "import jax, mujoco; print('devices', jax.devices(), 'jax', jax.__version__, 'mujoco', mujoco.__version__)"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
NGPU=$(nvidia-smi -L 2>/dev/null | wc -l); GPP=${GPUS_PER_PROCESS:-1}
if [ "$GPP" = 0 ] || [ "$NGPU" = 0 ]; then PLACE=(--cpu-devices 1); NDEV=2; else PLACE=(--gpus "$GPP"); NDEV=$(( NGPU / GPP )); fi
if [ -n "${SCALING:-}" ]; then
  echo "== $(( $(date +%s) - START )) s: weak scaling over processes $SCALING (timeout $(cap 540) s)"
  timeout "$(cap 540)" python3 -m benchmarks.scaling --processes "$SCALING" "${PLACE[@]}" --preset "$PRESET" \
    --envs "${SCALING_ENVS:-hc_disabled}" --out "$OUTDIR/scaling_processes.json" 2>&1 | quiet | grep -v '^{' | tail -12
fi
for SPEC in ${DIST_TRAIN:-}; do
  IFS=: read -r E A I <<< "$SPEC"
  echo "== $(( $(date +%s) - START )) s: $E $A over $NDEV processes, $I iterations (timeout $(cap 300) s)"
  W="$OUTDIR/dist_${E}_${A}_p$NDEV"
  timeout "$(cap 300)" python3 -m gralb_jax.launch -n "$NDEV" "${PLACE[@]}" -- python3 -m gralb_jax.train --distributed \
    --env "$E" --algo "$A" --preset "$PRESET" --workdir "$W" --no-progress --no-eval "trainer.num_iterations=$I" 2>&1 \
    | quiet | tee "$W.log" | tail -12
  rm -rf "$W/checkpoints"
done
for SPEC in ${COMPILE_COST:-}; do
  IFS=: read -r E A S <<< "$SPEC"
  echo "== $(( $(date +%s) - START )) s: compile cost $E $A S=$S (timeout $(cap 200) s)"
  timeout "$(cap 200)" python3 -m benchmarks.compile_cost --env "$E" --algo "$A" --preset "$PRESET" --seeds "$S" --compile \
    --out "$OUTDIR/compile_cost_${E}_${A}_s$S.json" 2>&1 | quiet | tail -8
done
if [ -n "${SEED_BATCH:-}" ]; then
  echo "== $(( $(date +%s) - START )) s: seed batch (timeout $(cap 240) s)"
  timeout "$(cap 240)" python3 -m benchmarks.seed_batch --env hc_disabled --algo grbal --preset "$PRESET" --seeds 1,5 \
    --iterations 3 --out "$OUTDIR/seed_batch.json" 2>&1 | quiet | tail -20
fi
for SPEC in ${PARTS:-}; do
  IFS=: read -r CELL SEED N EST <<< "$SPEC"
  LAST=$(( SEED + N - 1 )); NAME=${CELL}_s$SEED; [ "$LAST" -ne "$SEED" ] && NAME=$NAME-$LAST
  if [ "$(( $(left) - 15 ))" -lt "$EST" ]; then
    echo "== not started: $NAME (estimated $EST s, $(( $(left) - 15 )) s left)"; continue
  fi
  echo "== $(( $(date +%s) - START )) s: $NAME, $PRESET, estimated $EST s (timeout $(cap 100000) s)"
  T0=$(date +%s)
  timeout "$(cap 100000)" python3 -m experiments.reproduce --preset "$PRESET" --cells "$CELL" --seed "$SEED" --seeds "$N" \
    --iteration-episodes 0 --jobs 1 --no-progress --out "$RESULTS/$NAME" 2>&1 | quiet | tail -12
  echo "== $NAME: exit ${PIPESTATUS[0]} after $(( $(date +%s) - T0 )) s (estimated $EST s)"
done
du -sh "$GRALB_JAX_CACHE" 2>/dev/null | sed 's/^/compilation cache: /'
[ -d "$GRALB_JAX_CACHE" ] && tar czf "$OUTDIR/01_cache.tgz" -C "$GRALB_JAX_CACHE" . 2>/dev/null
# Results files, their metrics and evaluated episodes; not the checkpoints (hundreds of MB at paper size).
tar czf "$OUTDIR/00_grid.tgz" $(ls "$RESULTS"/*/*.json "$RESULTS"/*/runs/*/metrics.jsonl "$RESULTS"/*/runs/*/episodes_*.npz \
  "$OUTDIR"/*.json "$OUTDIR"/*.png "$OUTDIR"/*.log "$OUTDIR"/dist_*/metrics.jsonl 2>/dev/null) 2>/dev/null
ls -la "$OUTDIR"
