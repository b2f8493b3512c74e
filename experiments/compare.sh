#!/usr/bin/env bash
# GrBAL vs MB vs MB+DE on one env and preset: train GrBAL and MB, evaluate all three on the
# env's test tasks. Usage: bash experiments/compare.sh ENV PRESET [overrides...]
set -uo pipefail
ENVNAME=$1; PRESET=$2; shift 2
PY=${PY:-python3}
for ALGO in grbal mb; do
  WD=runs/compare/${ENVNAME}_${ALGO}_${PRESET}
  rm -rf "$WD"
  $PY -m gralb_jax.train --env "$ENVNAME" --algo $ALGO --preset "$PRESET" --workdir "$WD" --no-progress --no-eval "$@" | tail -2
done
for SPEC in grbal:grbal mb:mb mb:mbde; do
  SRC=${SPEC%%:*}; AS=${SPEC##*:}
  $PY -m gralb_jax.eval --checkpoint runs/compare/${ENVNAME}_${SRC}_${PRESET} --algo $AS --episodes 4 \
    --out runs/compare/${ENVNAME}_${AS}_${PRESET}_eval.json
done
