#!/bin/sh
# The planning-step study of docs/driving.md: grid at density 3.0 on both roads, seeds 0-19, the
# cpu preset, each setting of the safe step changed one at a time (obstacle prediction, the
# ellipse's longitudinal margin, the headway, the obstacle slots). The shipped setting itself is
# the first 20 episodes of the density-3.0 cells of full_table.sh. Resumable like every bench run.
#
#   sh docs/driving/step_study.sh            # grid, both roads, density 3.0, 20 episodes per setting
#   sh docs/driving/step_study.sh margin     # grid with a 0.3 m collision margin (the shipped
#                                            # step: 0.6 m), every cell of both roads, 50 episodes
#                                            # per cell, one core per road
#   sh docs/driving/step_study.sh penalty    # grid at 1000 x 100 with the penalties of 100
#                                            # (ProjectionConfig's) and of 500 (the paper
#                                            # preset's), two cells, 50 episodes each, one core
#                                            # per setting, into docs/driving/penalty-study
set -e
PYTHON=${PYTHON:-python}
OUT=${OUT:-docs/driving/step-study}

# "taskset -c CORE" where taskset exists and there are two cores or more, else nothing
pin() {
    if command -v taskset >/dev/null 2>&1 && [ "$(nproc)" -ge 2 ]; then echo "taskset -c $1"; fi
}

variant() {
    name=$1
    lanes=$2
    core=$3
    shift 3
    $(pin "$core") $PYTHON -m diffproj bench --planner grid --lanes "$lanes" --density 3.0 --episodes 20 --seed 0 \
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

# The collision margin of 0.3 m (shipped: 0.6 m) in every cell of grid: seeds 0-49 like
# the tables, the four-lane road on core 0, the two-lane road on core 1.
margin_road() {
    lanes=$1
    core=$2
    $(pin "$core") $PYTHON -m diffproj bench --planner grid --lanes "$lanes" --density 1.5 2.5 3.0 --seed 0 \
        --preset cpu --out "$OUT/margin-0.3-grid-$lanes-lane" --quiet --sim collision_margin=0.3
}

margin_study() {
    margin_road 4 0 &
    four=$!
    margin_road 2 1
    wait $four
}

# The paper preset's penalties (rho_obstacle = rho_acceleration = 500) against ProjectionConfig's
# (100): grid at the paper preset's 1000 x 100 on the cpu preset's clock and episodes (15 s,
# 10 Hz / 5 Hz), seeds 0-49, two lanes at 3.0 and four lanes at 2.5. "--preset cpu" at the paper
# preset's sizes against "--preset paper" on the cpu preset's clock: nothing else differs.
penalty_cell() {
    name=$1
    core=$2
    lanes=$3
    density=$4
    shift 4
    $(pin "$core") $PYTHON -m diffproj bench --planner grid --lanes "$lanes" --density "$density" --episodes 50 \
        --seed 0 --batch 1000 --iterations 100 --out "${PENALTY_OUT:-docs/driving/penalty-study}/$name-$lanes-lane" \
        --quiet "$@"
}

penalty_setting() {
    name=$1
    core=$2
    shift 2
    penalty_cell "$name" "$core" 2 3.0 "$@"
    penalty_cell "$name" "$core" 4 2.5 "$@"
}

if [ "${1:-}" = "penalty" ]; then
    penalty_setting rho-100 0 --preset cpu &
    first=$!
    penalty_setting rho-500 1 --preset paper --duration 15 --sim simulation_frequency=10 --sim policy_frequency=5
    wait $first
    exit 0
fi
if [ "${1:-}" = "margin" ]; then
    margin_study
    exit 0
fi
study 4 0 &
four=$!
study 2 1
wait $four
