"""One training step of each network: gradient unrolled through K iterations against the
implicit gradient at the polished fixed point, alternated in one process.

    python benchmarks/training_step.py [--data data/expert] [--batch 32] [--repeats 5]

Uses the first rows of an expert dataset (written by ``diffproj collect``); the cpu preset's
planner configuration (50 iterations) and ``TrainConfig`` defaults (unroll 10). Prints the
median seconds per step (compile excluded) and the ratio implicit / unrolled. Results go
to benchmarks/results/training_step.json.
"""

from __future__ import annotations

import argparse
import statistics
import sys

from timing import time_calls  # benchmarks/timing.py


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="data/expert")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default="benchmarks/results/training_step.json")
    args = ap.parse_args(argv)
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    from diffproj.io import atomic_write_json
    from diffproj.learn.data import load_dataset
    from diffproj.learn.train import TrainConfig, init_model, loss_fn
    from diffproj.planner import Planner
    from diffproj.sim.config import get_preset
    from diffproj.sim.settings import BenchSettings, planner_config

    data = load_dataset(args.data)
    rows = {k: jnp.asarray(v[: args.batch]) for k, v in data.items() if k not in ("seed", "step")}
    planner = Planner(planner_config(BenchSettings(preset=get_preset("cpu")), 4, 1.5))
    result = {"batch": args.batch, "repeats": args.repeats, "median_s": {}}
    for kind in ("cvae", "mlp"):
        steps = {}
        for gradient in ("unrolled", "implicit"):
            cfg = TrainConfig(kind=kind, gradient=gradient)
            model = init_model(cfg, planner.config)
            step = eqx.filter_jit(eqx.filter_value_and_grad(
                lambda m, r, k, cfg=cfg: loss_fn(m, r, k, 1.0, planner, cfg), has_aux=True))
            jax.block_until_ready(step(model, rows, jax.random.PRNGKey(0)))  # compile
            steps[gradient] = (step, model, [])
        for i in range(args.repeats):
            for gradient, (step, model, times) in steps.items():
                times += time_calls(step, model, rows, jax.random.PRNGKey(i + 1), repeats=1)
        med = {g: statistics.median(t) for g, (_, _, t) in steps.items()}
        result["median_s"][kind] = med
        print(f"{kind}: unrolled {med['unrolled']:.3f} s, implicit {med['implicit']:.3f} s per step of "
              f"{args.batch} rows ({med['implicit'] / med['unrolled']:.1f}x)", flush=True)
        atomic_write_json(args.out, result)
    return 0


if __name__ == "__main__":
    from diffproj import configure_cpu

    configure_cpu()  # before the first JAX computation
    sys.exit(main())
