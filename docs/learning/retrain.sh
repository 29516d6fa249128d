#!/bin/sh
# The self-supervised (MLP) recipe retrained from scratch, and one training change, on a
# dataset collected again with the command of diffproj/data/weights/README.md (data/expert):
# - the shipped recipe (meta-cost, w = 0.01, 10 unrolled iterations) with seeds 0 and 1;
# - seed 0 with 40 detached iterations before the 10 unrolled ones (--detached 40): the loss
#   is the meta-cost after the planner's 50 iterations, its gradient truncated to the last 10.
# The --unroll 50 figures of docs/results.md are the first 300 of the 2000 steps of
#   train --seed 0 --unroll 50 --out runs/mlp-unroll50
# (stopped there; its runs/mlp-unroll50/checkpoint.json holds every step's gradient norm), and
# seed 0's are the same steps of runs/mlp-control/checkpoint.json.
# Each network drives 50 episodes at density 3.0 on both roads (seeds 0-49, cpu preset), beside
# grid on the same seeds and host, so that every speed difference is paired within one host.
#
#   sh docs/learning/retrain.sh
#   python docs/driving_tables.py --section retrain
#
# Cost on the 2-core AVX2 (Zen 3) host: the data 51 min (29 min on one core, then 22 min on
# two), each training 8-12 min on one core, each 50-episode cell 4.5-5.5 min and each
# convergence run 5 min on one core.
set -e
PYTHON=${PYTHON:-python}
OUT=${OUT:-docs/learning/retrain}
pin() { if command -v taskset >/dev/null 2>&1 && [ "$(nproc)" -ge 2 ]; then echo "taskset -c $1"; fi; }
train() { $PYTHON -m diffproj train mlp --objective meta-cost --meta-weight 0.01 --data data/expert --steps 2000 --quiet "$@"; }
$(pin 0) train --seed 0 --out runs/mlp-control &
$(pin 1) train --seed 1 --out runs/mlp-control-seed1
wait
$(pin 0) train --seed 0 --detached 40 --out runs/mlp-detached40
drive() { # name planner [weights]
    w=${3:+--weights $3}
    $(pin 0) $PYTHON -m diffproj bench --planner $2 $w --lanes 4 --density 3.0 --seed 0 --preset cpu \
        --out "$OUT/$1-4-lane" --quiet &
    $(pin 1) $PYTHON -m diffproj bench --planner $2 $w --lanes 2 --density 3.0 --seed 0 --preset cpu \
        --out "$OUT/$1-2-lane" --quiet
    wait
}
drive grid grid
drive mlp-seed0 self-supervised runs/mlp-control/mlp.eqx
drive mlp-seed1 self-supervised runs/mlp-control-seed1/mlp.eqx
drive mlp-detached40 self-supervised runs/mlp-detached40/mlp.eqx
drive mlp-shipped self-supervised
converge() { $PYTHON docs/learned_convergence.py --weights self-supervised=$2 --out "runs/convergence-$1" > /dev/null
    $PYTHON docs/learning/variants.py --sampler self-supervised --keep "runs/convergence-$1.json" "$OUT/convergence-$1.json"; }
converge mlp-seed0 runs/mlp-control/mlp.eqx
converge mlp-seed1 runs/mlp-control-seed1/mlp.eqx
converge mlp-detached40 runs/mlp-detached40/mlp.eqx
for name in mlp-control mlp-control-seed1 mlp-detached40; do
    cp runs/$name/mlp.json "$OUT/$name-weights.json"
done
