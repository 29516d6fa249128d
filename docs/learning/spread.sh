#!/bin/sh
# The shipped networks with shared shifts: each of the 250 samples gets one speed shift N(0, 5^2)
# m/s on all its speed inputs and one lateral shift N(0, 4^2) m on all its offsets (diffproj bench
# --shift-std 5,4; for the MLP on top of its per-input spread). The MLP drives 50 episodes per road
# and density, the CVAE 50 per road at density 3.0 (seeds 0-49, cpu preset), paired with grid on
# the same seeds and host: grid at densities 1.5 and 2.5 here, at 3.0 the grid runs of
# docs/learning/retrain.sh. Then the convergence of the shifted samplers' own samples on the 88
# scenes (docs/learned_convergence.py).
#
#   sh docs/learning/spread.sh
#   python docs/driving_tables.py --section spread
#
# The shifts (5 m/s, 4 m) were chosen on the tuning seeds 500-519 (four lanes, density 3.0), not on
# these. Cost on the 2-core AVX2 (Zen 3) host, one core per road: about 15 min for the MLP's 150
# episodes, 10 min for grid's 100 and 5 min for the CVAE's 50; the convergence run 5 min.
set -e
PYTHON=${PYTHON:-python}
OUT=${OUT:-docs/learning/spread}
pin() { if command -v taskset >/dev/null 2>&1 && [ "$(nproc)" -ge 2 ]; then echo "taskset -c $1"; fi; }
road() { # lanes core
    $(pin $2) $PYTHON -m diffproj bench --planner self-supervised --shift-std 5,4 --lanes $1 --density 3.0 1.5 2.5 \
        --seed 0 --preset cpu --out "$OUT/self-supervised-shift-$1-lane" --quiet
    $(pin $2) $PYTHON -m diffproj bench --planner grid --lanes $1 --density 1.5 2.5 --seed 0 --preset cpu \
        --out "$OUT/grid-$1-lane" --quiet
    $(pin $2) $PYTHON -m diffproj bench --planner supervised --shift-std 5,4 --lanes $1 --density 3.0 --seed 0 \
        --preset cpu --out "$OUT/supervised-shift-$1-lane" --quiet
}
road 4 0 &
road 2 1
wait
$PYTHON docs/learned_convergence.py --shift-std 5,4 --out runs/convergence-shift > /dev/null
$PYTHON docs/learning/variants.py --sampler self-supervised --keep runs/convergence-shift.json "$OUT/convergence-shift.json"
$PYTHON docs/learning/variants.py --sampler supervised --keep runs/convergence-shift.json "$OUT/convergence-shift-cvae.json"
