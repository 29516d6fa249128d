#!/bin/sh
# The paper preset's penalties in driving (docs/driving.md, "The paper preset's penalties"):
# grid at batch 1000 x 100 iterations, the cpu preset's clock and episodes (15 s, 10 Hz / 5 Hz),
# seeds 0-49, on two lanes at density 3.0 and four lanes at 2.5, once with ProjectionConfig's
# penalties (100 on every residual: --preset cpu at the paper preset's sizes) and once with the
# paper preset's (rho_obstacle = rho_acceleration = 500: --preset paper on the cpu preset's
# clock). Nothing else differs between the two runs of a cell. One core per penalty setting;
# resumable like every bench run.
#
#   sh docs/driving/penalty_study.sh
set -e
PYTHON=${PYTHON:-python}
OUT=${OUT:-docs/driving/penalty-study}

# "taskset -c CORE" where taskset exists and there are two cores or more, else nothing
pin() {
    if command -v taskset >/dev/null 2>&1 && [ "$(nproc)" -ge 2 ]; then echo "taskset -c $1"; fi
}

cell() {
    name=$1
    core=$2
    lanes=$3
    density=$4
    shift 4
    $(pin "$core") $PYTHON -m diffproj bench --planner grid --lanes "$lanes" --density "$density" --episodes 50 \
        --seed 0 --batch 1000 --iterations 100 --out "$OUT/$name-$lanes-lane" --quiet "$@"
}

default() {
    cell rho-100 0 2 3.0 --preset cpu
    cell rho-100 0 4 2.5 --preset cpu
}

paper() {
    cell rho-500 1 2 3.0 --preset paper --duration 15 --sim simulation_frequency=10 --sim policy_frequency=5
    cell rho-500 1 4 2.5 --preset paper --duration 15 --sim simulation_frequency=10 --sim policy_frequency=5
}

default &
first=$!
paper
wait $first
