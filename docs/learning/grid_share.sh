#!/bin/sh
# The learned samplers mixed with the road-wide grid (diffproj bench --grid-share 0.1: the first
# tenth of each batch from the grid planner's grid, the rest from the network; and 0.5, half of
# it), against the network alone, at density 3.0 on both roads (seeds 0-49, cpu preset):
# - the convergence measurement of docs/learned_convergence.py with the mixed samplers;
# - supervised alone, and supervised and self-supervised mixed at both shares, driven on the host of
#   docs/learning/retrain.sh, whose grid and shipped-MLP runs (the same seeds) they are paired with.
#
#   sh docs/learning/grid_share.sh
#   python docs/driving_tables.py --section grid-share
#
# Resumable (each diffproj bench skips the episodes already in its --out). Cost on the 2-core
# AVX2 (Zen 3) host: the convergence run about 3 min, each 50-episode cell 5-8 min on one core.
set -e
PYTHON=${PYTHON:-python}
OUT=${OUT:-docs/learning/grid-share}
pin() { if command -v taskset >/dev/null 2>&1 && [ "$(nproc)" -ge 2 ]; then echo "taskset -c $1"; fi; }
drive() { # name planner [options]
    name=$1
    planner=$2
    shift 2
    $(pin 0) $PYTHON -m diffproj bench --planner "$planner" "$@" --lanes 4 --density 3.0 --seed 0 --preset cpu \
        --out "$OUT/$name-4-lane" --quiet &
    $(pin 1) $PYTHON -m diffproj bench --planner "$planner" "$@" --lanes 2 --density 3.0 --seed 0 --preset cpu \
        --out "$OUT/$name-2-lane" --quiet
    wait
}
drive supervised supervised
drive supervised-mixed supervised --grid-share 0.1
drive self-supervised-mixed self-supervised --grid-share 0.1
drive self-supervised-half self-supervised --grid-share 0.5
drive supervised-half supervised --grid-share 0.5
$PYTHON docs/learned_convergence.py --grid-share 0.1 --out "$OUT/convergence" > /dev/null
$PYTHON docs/learned_convergence.py --grid-share 0.5 --out "$OUT/convergence-half" > /dev/null
