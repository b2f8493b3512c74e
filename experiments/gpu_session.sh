#!/usr/bin/env bash
# Every GPU run in one device call, under a global deadline; each step's timeout is cut to the time
# left and every result is copied to $OUT as it lands. Timed work runs alone; untimed work (evaluation
# returns, the precision study, physics compilation) shares the machine.
#   0. PROFILE=1: kernel-time profiles of the MPPI step (benchmarks/profile.py; PROFILE_ARGS to pass options), with
#      the optimised HLO of each program under hlo/
#      BENCH=S (BENCH_VARIANTS=dtype:unroll,... for the planner rows; BENCH_ITER_ARGS="section.field=value ..." for the
#      iteration row): `make bench`'s planner, meta-step and iteration parts (paper size; BENCH_PARTS to choose), at most S s
#   1. timed, one at a time, per env in ENVS (default both): paper presets of GrBAL and MB, collection
#      and meta-training timed apart (split_timing): ITERS iterations, or with TIME_BUDGET=S the
#      preset's iterations until S seconds of training
#   2. untimed, concurrently: GrBAL, MB and MB+DE (the MB checkpoint with the test-time DE step) on
#      each env's test tasks; with PRECISION=1 the precision study (TF32, bf16) on the GrBAL
#      checkpoint, returns on PRECISION_TASKS; the physics bench's compilation (PHYSICS_ENVS)
#   3. timed, alone, once 2 is done: physics throughput at batch 1 / 1024 / 8192, ours vs brax MJX
#      vs C MuJoCo
#   4. OBS_PASS=B: timed, alone: our ant's observation passes, frame_skip and unfused model vs brax's ant at batch B (benchmarks/obs_pass.py)
#   5. LATENCY=1: the batch-1 planner latency sweep over XLA flag sets (benchmarks/latency.py), per
#      dtype in LATENCY_DTYPES (default float32 bfloat16); LATENCY_FLAG_SETS=a,b picks the sets (default all),
#      LATENCY_ARGS passes other options (e.g. "--unroll 15")
# At the end, $OUT/00_results.tgz (with OUT set) holds every file (the device returns at most 8 files per call).
# PRESET and SIZE (default paper) let the whole script run at tiny size on a CPU to check it.
# Usage (on the GPU machine, wheels carried in .whl):
#   [PROFILE=1] [ENVS=...|none] [ALGOS="grbal mb"] [SEED=N] [TRAIN_ARGS="section.field=value ..."] [TRAIN=0] [TIME_BUDGET=S] [TRAIN_TIMEOUT=S] [BENCH=S] [PRECISION=1] [PHYSICS_ENVS=a,b|none] [OBS_PASS=B] \
#     bash experiments/gpu_session.sh DEADLINE_S [ITERS] [EVAL_EPISODES]
set -uo pipefail
DEADLINE=$1; ITERS=${2:-2}; EPISODES=${3:-}
# SEED=N trains with seed=N and tags that run's folders and files _sN (TAG=... names them instead);
# TRAIN_ARGS adds config overrides to training.
TAG=${TAG-${SEED:+_s$SEED}}; read -r -a EXTRA <<< "${TRAIN_ARGS:-}"; [ -n "${SEED:-}" ] && EXTRA+=("seed=$SEED")
OUTDIR=${OUT:-runs/gpu}; mkdir -p "$OUTDIR"
export PYTHONUNBUFFERED=1 GRALB_JAX_CACHE=/tmp/jax_cache XLA_PYTHON_CLIENT_PREALLOCATE=false
START=$(date +%s)
left() { echo $(( DEADLINE - ($(date +%s) - START) )); }
cap() { local l; l=$(left); [ "$l" -lt "$1" ] && echo "$l" || echo "$1"; }
quiet() { grep -v -i "warp\|settotalmass\|compile()"; }
python3 -c "import jax, mujoco, flax, optax; print('devices', jax.devices(), 'jax', jax.__version__, 'mujoco', mujoco.__version__)"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
if [ -n "${PROFILE:-}" ]; then
  echo "== profile planner (timeout $(cap 200) s)"
  read -r -a PARGS <<< "${PROFILE_ARGS:-}"
  timeout "$(cap 200)" python3 -m benchmarks.profile --out "$OUTDIR/profile.json" --hlo-dir "$OUTDIR/hlo" \
    ${PARGS[@]+"${PARGS[@]}"} 2>&1 | quiet | tail -60
fi
if [ -n "${BENCH:-}" ]; then
  echo "== bench planner,meta,iteration (timeout $(cap "$BENCH") s)"
  timeout "$(cap "$BENCH")" python3 -m benchmarks.run --size "${SIZE:-paper}" --only "${BENCH_PARTS:-planner,meta,iteration}" \
    ${BENCH_VARIANTS:+--planner-variants "$BENCH_VARIANTS"} ${BENCH_ITER_ARGS:+--iteration-overrides $BENCH_ITER_ARGS} --out "$OUTDIR/bench_paper.json" 2>&1 | quiet | tail -40
fi
ENVS=${ENVS:-hc_disabled ant_crippled}
[ "$ENVS" = none ] && ENVS=""
TRAIN_ENVS=$ENVS; [ "${TRAIN:-1}" = 0 ] && TRAIN_ENVS=""  # TRAIN=0: evaluate checkpoints left by an earlier call
for ENVNAME in $TRAIN_ENVS; do
  for ALGO in ${ALGOS:-grbal mb}; do
    WD=runs/gpu/${ENVNAME}_${ALGO}${TAG}; rm -rf "$WD"
    T=$(cap "${TRAIN_TIMEOUT:-$(( ${TIME_BUDGET:-160} + 120 ))}"); [ "$T" -le 5 ] && break 2
    echo "== $(( $(date +%s) - START )) s: train $ENVNAME $ALGO ${PRESET:-paper} (timeout $T s)"
    if [ -n "${TIME_BUDGET:-}" ]; then LENGTH=(--time-budget "$TIME_BUDGET"); else LENGTH=(trainer.num_iterations=$ITERS); fi
    timeout "$T" python3 -m gralb_jax.train --env "$ENVNAME" --algo $ALGO --preset "${PRESET:-paper}" --workdir "$WD" \
      --no-progress --no-eval execution.split_timing=true "${LENGTH[@]}" ${EXTRA[@]+"${EXTRA[@]}"} 2>&1 | quiet | tail -6
    cp "$WD/metrics.jsonl" "$OUTDIR/${ENVNAME}_${ALGO}${TAG}_metrics.jsonl" 2>/dev/null
  done
done
echo "== $(( $(date +%s) - START )) s: untimed jobs"
BARRIER=$(mktemp -u /tmp/gralb_barrier.XXXX); PIDS=()
for ENVNAME in $ENVS; do
  for SPEC in grbal:grbal mb:mb mb:mbde; do
    SRC=${SPEC%%:*}; AS=${SPEC##*:}
    [ -d runs/gpu/${ENVNAME}_${SRC}${TAG}/checkpoints ] || continue
    timeout "$(cap 240)" python3 -m gralb_jax.eval --checkpoint runs/gpu/${ENVNAME}_${SRC}${TAG} --algo $AS \
      ${EPISODES:+--episodes $EPISODES} --out "$OUTDIR/${ENVNAME}_${AS}${TAG}_eval.json" > "$OUTDIR/${ENVNAME}_${AS}${TAG}_eval.log" 2>&1 &
    PIDS+=($!)
  done
  if [ -n "${PRECISION:-}" ] && [ -d runs/gpu/${ENVNAME}_grbal${TAG}/checkpoints ]; then
    timeout "$(cap 300)" python3 -m benchmarks.precision --checkpoint runs/gpu/${ENVNAME}_grbal${TAG} --tasks "${PRECISION_TASKS:-b}" \
      --variants "${PRECISION_VARIANTS:-highest,default,bf16,bf16pass,tf32,fp16}" --out "$OUTDIR/${ENVNAME}${TAG}_precision.json" \
      > "$OUTDIR/${ENVNAME}${TAG}_precision.log" 2>&1 &
    PIDS+=($!)
  fi
done
PHYS=${PHYSICS_ENVS:-hc_disabled,ant_crippled,hc_slope,hc_pier,arm_force}
if [ "$PHYS" != none ]; then
  timeout "$(left)" python3 -m benchmarks.run --size "${SIZE:-paper}" --only physics --out "$OUTDIR/physics_paper.json" \
    --physics-envs "$PHYS" --physics-after "$BARRIER" > "$OUTDIR/physics.log" 2>&1 &
  PHYS_PID=$!
fi
for p in "${PIDS[@]}"; do wait "$p"; done
touch "$BARRIER"
echo "== $(( $(date +%s) - START )) s: untimed jobs done"
for f in "$OUTDIR"/*_eval.log "$OUTDIR"/*_precision.log; do
  [ -f "$f" ] && { echo "-- $f"; quiet < "$f" | tail -9; }
done
if [ -n "${PHYS_PID:-}" ]; then
  wait "$PHYS_PID"; echo "-- physics"; quiet < "$OUTDIR/physics.log" | tail -32
fi
rm -f "$BARRIER"
if [ -n "${OBS_PASS:-}" ]; then
  T=$(cap 240)
  echo "== $(( $(date +%s) - START )) s: obs_pass (passes, frames, unfused) vs brax, ant, batch $OBS_PASS (timeout $T s)"
  timeout "$T" python3 -m benchmarks.obs_pass --env ant_crippled --batch "$OBS_PASS" --steps 20 \
    --out "$OUTDIR/obs_pass_ant_b$OBS_PASS.json" 2>&1 | quiet | tail -3
fi
if [ -n "${LATENCY:-}" ]; then
  for DT in ${LATENCY_DTYPES:-float32 bfloat16}; do
    T=$(cap 200); [ "$T" -le 20 ] && break
    echo "== $(( $(date +%s) - START )) s: batch-1 planner latency sweep $DT (timeout $T s)"
    read -r -a LARGS <<< "${LATENCY_ARGS:-}"
    timeout "$T" python3 -m benchmarks.latency --sweep --dtype "$DT" ${LATENCY_FLAG_SETS:+--flag-sets "$LATENCY_FLAG_SETS"} \
      ${LARGS[@]+"${LARGS[@]}"} --out "$OUTDIR/latency_$DT.json" 2>&1 | quiet \
      | python3 -c "import sys, json
for l in sys.stdin:
    r = json.loads(l) if l.startswith('{') else None
    print({k: r.get(k) for k in ('flag_set', 'per_call_ms', 'in_scan_ms', 'control_loop_ms', 'control_loop_donated_ms', 'per_horizon_step_us', 'error') if k in r} if r else l.rstrip())"
  done
fi
# The device returns at most 8 files per call, the first by name: one archive of everything, named to sort first.
# Only into the device's $OUT: the default folder, runs/gpu, also holds the runs' checkpoints.
[ -n "${OUT:-}" ] && tar czf /tmp/00_results.tgz -C "$OUTDIR" . && mv /tmp/00_results.tgz "$OUTDIR/"
echo "total $(( $(date +%s) - START )) s"
