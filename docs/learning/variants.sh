#!/bin/sh
# Training variants of the learned planners, measured on the safe-step expert data (data/expert,
# the `diffproj collect` command of diffproj/data/weights/README.md):
# - the self-supervised (MLP) loss as the paper writes it, the meta-cost
#   c_res(xi_K) + w ||xd_K - v_des||_2, at w = 0.003 / 0.01 / 0.03 / 0.1 (the shipped MLP is
#   w = 0.01), and the residual-sum objective (c_res summed over the 10 unrolled iterations plus
#   0.5 x the RMS speed deviation);
# - the CVAE without the self-supervision term (s = 0; the shipped CVAE has s = 0.05).
# Each network is (1) driven for 50 episodes at density 3.0 on both roads (seeds 0-49, cpu
# preset) and (2) measured by docs/learned_convergence.py (the share of its own samples that
# converge, and the scenes it covers).
#
#   sh docs/learning/variants.sh
#   python docs/driving_tables.py --section variants
#
# Cost on the 2-core AVX-512 host: each training 2.5-4.5 min on one core, each 50-episode cell
# about 2 min, each convergence run about 2 min.
set -e
PYTHON=${PYTHON:-python}
OUT=${OUT:-docs/learning/variants}
pin() { if command -v taskset >/dev/null 2>&1 && [ "$(nproc)" -ge 2 ]; then echo "taskset -c $1"; fi; }
train() { $PYTHON -m diffproj train "$@" --data data/expert --seed 0 --steps 2000 --quiet; }
for w in 0.003 0.01 0.03 0.1; do
    train mlp --objective meta-cost --meta-weight $w --out runs/mlp-w$w
done
train mlp --objective residual-sum --out runs/mlp-residual-sum
train cvae --residual-weight 0 --out runs/cvae-s0
measure() { # name planner sampler weights
    $(pin 0) $PYTHON -m diffproj bench --planner $2 --weights $4 --lanes 4 --density 3.0 --seed 0 --preset cpu \
        --out "$OUT/$1-4-lane" --quiet &
    $(pin 1) $PYTHON -m diffproj bench --planner $2 --weights $4 --lanes 2 --density 3.0 --seed 0 --preset cpu \
        --out "$OUT/$1-2-lane" --quiet
    wait
    $PYTHON docs/learned_convergence.py --weights $3=$4 --out "runs/convergence-$1" > /dev/null
    $PYTHON docs/learning/variants.py --sampler $3 --keep "runs/convergence-$1.json" "$OUT/convergence-$1.json"
}
for w in 0.003 0.01 0.03 0.1; do
    measure mlp-w$w self-supervised self-supervised runs/mlp-w$w/mlp.eqx
done
measure mlp-residual-sum self-supervised self-supervised runs/mlp-residual-sum/mlp.eqx
measure cvae-s0 supervised supervised runs/cvae-s0/cvae.eqx
