#!/bin/sh
# The driving tables of docs/driving.md and docs/results.md: every planner on both roads,
# densities 1.5 / 2.5 / 3.0, 50 episodes per cell (seeds 0-49, the same for every planner), at
# the cpu preset's own sizes (250 samples x 50 iterations), with the safe planning step; and
# grid and batch again with the published planning step (--step published), for the paired
# comparison on the same seeds. Then, at density 3.0 only: grid and the four learned planners on
# seeds 50-99 (cpu-{4,2}-lane-extra: with the tables' seeds 0-49, 100 episodes per cell), and the
# grid and the two learned planners at 25 and 75 projection iterations (cpu-{4,2}-lane-iter25, -iter75: the
# paper's Table I with the tables' 50).
#
# Resumable: each `diffproj bench` skips the episodes already in its --out, so an interrupted run
# is continued by running this script again. The two roads run as two processes, one core each
# (taskset, when it exists), so the "plan ms" columns are single-core times.
#
#   sh docs/driving/full_table.sh
#   OUT=results/tables sh docs/driving/full_table.sh
#
# Cost on a 2-core AMD EPYC host with AVX-512 (one core per road): 3,800 episodes, about 70 min
# (about 2 s per episode; the 25-iteration runs about 1.4 s).
set -e
PYTHON=${PYTHON:-python}
OUT=${OUT:-docs/driving}
# Runs in this order, so that an interrupted run has the safe step's grid and batch first, then the
# IDM anchor and MPPI, then grid and batch with the published step, then the learned planners.
RUNS=${RUNS:-"grid:safe batch:safe idm:safe mppi:safe grid:published batch:published supervised:safe self-supervised:safe supervised-noproj:safe self-supervised-noproj:safe"}
LEARNED="supervised self-supervised supervised-noproj self-supervised-noproj"

road() {
    lanes=$1
    core=$2
    pin=""
    if command -v taskset >/dev/null 2>&1 && [ "$(nproc)" -ge 2 ]; then pin="taskset -c $core"; fi
    for run in $RUNS; do
        planner=${run%%:*}
        step=${run##*:}
        out="$OUT/cpu-$lanes-lane"
        if [ "$step" = published ]; then out="$OUT/cpu-$lanes-lane-published"; fi
        $pin $PYTHON -m diffproj bench --planner "$planner" --lanes "$lanes" --density 1.5 2.5 3.0 \
            --seed 0 --preset cpu --step "$step" --out "$out" --quiet
    done
    $pin $PYTHON -m diffproj bench --planner grid $LEARNED --lanes "$lanes" --density 3.0 --seed 50 \
        --preset cpu --out "$OUT/cpu-$lanes-lane-extra" --quiet
    for iterations in 25 75; do
        $pin $PYTHON -m diffproj bench --planner grid supervised self-supervised --lanes "$lanes" --density 3.0 \
            --seed 0 --preset cpu --iterations $iterations --out "$OUT/cpu-$lanes-lane-iter$iterations" --quiet
    done
}

road 4 0 &
four=$!
road 2 1
wait $four
for lanes in 4 2; do
    $PYTHON -m diffproj report "$OUT/cpu-$lanes-lane"
    $PYTHON -m diffproj report --collisions "$OUT/cpu-$lanes-lane" > /dev/null
    $PYTHON -m diffproj report --collisions "$OUT/cpu-$lanes-lane-published" > /dev/null
    $PYTHON -m diffproj report "$OUT/cpu-$lanes-lane" "$OUT/cpu-$lanes-lane-published"
done
