#!/bin/sh
# The full driving table of docs/driving.md: grid, batch, mppi and idm; four lanes;
# densities 1.5 / 2.5 / 3.0; 50 episodes per cell (seeds 0-49, the same for every planner).
#
# Resumable: each call of `diffproj bench` skips the episodes already in $OUT/episodes.jsonl,
# so an interrupted run is continued by running this script again. The idm episodes are
# already in docs/driving/cpu-four-lane-50 (run on 2026-12-16); the JAX planners are appended.
#
#   sh docs/driving/full_table.sh                   # one process, episodes one after another
#   RAY=local sh docs/driving/full_table.sh         # one Ray task per episode (all local cores)
#   OUT=results/table PRESET=paper sh docs/driving/full_table.sh
#   LANES=2 OUT=docs/driving/cpu-two-lane-50 sh docs/driving/full_table.sh   # the two-lane road
#
# Cost on the 2-core VM at the cpu preset (from a 2-episode grid probe, see docs/driving.md):
# about 12 s per grid or batch episode, 4 s per mppi episode, 2 s per idm episode, i.e. roughly
# 150 x (12 + 12 + 4 + 2) s = 75 min in one process.
set -e
PYTHON=${PYTHON:-python}
LANES=${LANES:-4}
OUT=${OUT:-docs/driving/cpu-four-lane-50}
PRESET=${PRESET:-cpu}
EPISODES=${EPISODES:-50}
for planner in idm mppi grid batch; do
    $PYTHON -m diffproj bench --planner "$planner" --lanes "$LANES" --density 1.5 2.5 3.0 --episodes "$EPISODES" \
        --seed 0 --preset "$PRESET" --out "$OUT" --quiet ${RAY:+--ray "$RAY"}
done
$PYTHON -m diffproj report "$OUT"
