#!/bin/sh
# The planning-step study of docs/driving.md: grid at density 3.0 on both roads, seeds 0-19, the
# cpu preset, each setting of the safe step changed one at a time (obstacle prediction, the
# ellipse's longitudinal margin, the headway, the obstacle slots). The shipped setting itself is
# the first 20 episodes of the density-3.0 cells of full_table.sh. Resumable like every bench run.
#
#   sh docs/driving/step_study.sh            # grid, both roads, density 3.0, 20 episodes per setting
#   sh docs/driving/step_study.sh batch      # Batch-MPC, four lanes, density 2.5, 50 episodes per setting
#   sh docs/driving/step_study.sh margin     # grid and Batch-MPC with a 0.6 m collision margin, every
#                                            # cell of both roads, 50 episodes per cell, one core
set -e
PYTHON=${PYTHON:-python}
OUT=${OUT:-docs/driving/step-study}

variant() {
    name=$1
    lanes=$2
    core=$3
    shift 3
    pin=""
    if command -v taskset >/dev/null 2>&1 && [ "$(nproc)" -ge 2 ]; then pin="taskset -c $core"; fi
    $pin $PYTHON -m diffproj bench --planner grid --lanes "$lanes" --density 3.0 --episodes 20 --seed 0 \
        --preset cpu --out "$OUT/$name-$lanes-lane" --quiet "$@"
}

study() {
    lanes=$1
    core=$2
    variant constant-velocity "$lanes" "$core" --sim prediction=constant-velocity
    variant lane-following "$lanes" "$core" --sim prediction=lane-following
    variant braking-lane "$lanes" "$core" --sim prediction=braking-lane
    variant margin-0 "$lanes" "$core" --sim longitudinal_margin=0
    variant margin-4 "$lanes" "$core" --sim longitudinal_margin=4
    variant headway-0 "$lanes" "$core" --sim headway=0
    variant clearance-0 "$lanes" "$core" --sim clearance=0
    variant distance-slots "$lanes" "$core" --sim obstacle_ranking=distance
}

# Batch-MPC at four lanes, density 2.5 (the one cell of the tables above its collision limit):
# seeds 0-49 like the tables, one setting changed at a time, one core.
batch_variant() {
    name=$1
    shift
    pin=""
    if command -v taskset >/dev/null 2>&1 && [ "$(nproc)" -ge 2 ]; then pin="taskset -c 0"; fi
    $pin $PYTHON -m diffproj bench --planner batch --lanes 4 --density 2.5 --seed 0 --preset cpu \
        --out "$OUT/batch-4-lane-d2.5-$name" --quiet "$@"
}

batch_cell() {
    batch_variant clearance-2.5 --sim clearance=2.5
    batch_variant collision-margin-0.6 --sim collision_margin=0.6
    batch_variant constant-velocity --sim prediction=constant-velocity
}

# The collision margin of 0.6 m (shipped: 0.3 m) in every cell of grid and Batch-MPC, the four-lane
# road first: seeds 0-49 like the tables, one core.
margin_study() {
    pin=""
    if command -v taskset >/dev/null 2>&1 && [ "$(nproc)" -ge 2 ]; then pin="taskset -c 0"; fi
    for lanes in 4 2; do
        for planner in grid batch; do
            $pin $PYTHON -m diffproj bench --planner "$planner" --lanes "$lanes" --density 1.5 2.5 3.0 --seed 0 \
                --preset cpu --out "$OUT/margin-0.6-$planner-$lanes-lane" --quiet --sim collision_margin=0.6
        done
    done
}

if [ "${1:-}" = "margin" ]; then
    margin_study
    exit 0
fi
if [ "${1:-}" = "batch" ]; then
    batch_cell
    exit 0
fi
study 4 0 &
four=$!
study 2 1
wait $four
