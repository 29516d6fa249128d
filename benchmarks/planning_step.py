"""One planning step of each driving planner, on a real highway-env scene.

    python benchmarks/planning_step.py [--planners grid batch mppi] [--sizes 1000x100 250x50]
                                       [--repeats 10] [--out benchmarks/results/planning_step.json]

A step is everything ``MotionPlanner.plan`` does: building the samples, the QP, the
projection (or MPPI's updates), selection and the copy back to the host. The scene is the
ego's view after reset in four-lane protocol traffic at density 2.5 (seed 0). Each size is
``batch x iterations`` (projection iterations; MPPI uses the preset's distribution updates:
30). Compilation happens in a warm-up call and is not timed. Results are written after each
configuration; a re-run skips what is already in --out unless --fresh is given. The target
is about 200 ms per step at 1000 x 100 on a 2-core CPU; the ratio to it is printed.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
from pathlib import Path

from timing import time_calls, time_once  # benchmarks/timing.py

TARGET_MS = 200.0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--planners", nargs="+", default=["grid", "batch", "mppi"])
    ap.add_argument("--sizes", nargs="+", default=["1000x100", "250x50"])
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--out", default="benchmarks/results/planning_step.json")
    ap.add_argument("--fresh", action="store_true")
    args = ap.parse_args(argv)

    import jax
    import numpy as np
    from tqdm import tqdm

    from diffproj.config import PlannerConfig
    from diffproj.io import atomic_write_json
    from diffproj.learn.weights import load_planner_model
    from diffproj.planners import LEARNED_NAMES, make_planner
    from diffproj.planners.base import StepContext
    from diffproj.sim.config import SimConfig, projection_for
    from diffproj.sim.env import make_env
    from diffproj.sim.observe import observe

    sim = SimConfig(lanes=4, vehicles_density=2.5)
    env = make_env(sim, a_max=8.0, steer_max=0.6)
    env.reset(seed=0)
    scene = observe(env, sim).scene
    env.close()

    out = Path(args.out)
    results = {} if args.fresh or not out.exists() else json.loads(out.read_text())
    results.setdefault("runs", {})
    results["machine"] = {"platform": platform.platform(), "cpu_count": os.cpu_count(), "jax": jax.__version__,
                          "device": str(jax.devices()[0]), "devices": len(jax.devices()),
                          "python": sys.version.split()[0]}
    todo = [(p, s) for s in args.sizes for p in args.planners]
    for name, size in tqdm(todo, desc="planning step", file=sys.stderr):
        key = f"{name}/{size}"
        if key in results["runs"]:
            continue
        batch, iterations = (int(v) for v in size.split("x"))
        config = PlannerConfig(projection=projection_for(sim, iterations=iterations, history=False))  # as driving
        model = load_planner_model(name) if name in LEARNED_NAMES else None
        planner = make_planner(name, config, batch, mppi_iterations=30, model=model)
        planner.reset(0)
        context = StepContext(step=0, dt=sim.dt, displacement=np.zeros(2))
        _, first = time_once(planner.plan, scene, context)
        times = time_calls(planner.plan, scene, context, repeats=args.repeats, setup=lambda: planner.reset(0))
        med = 1000 * float(np.median(times))
        results["runs"][key] = {"planner": name, "batch": batch, "iterations": iterations,
                                "median_ms": med, "min_ms": 1000 * float(np.min(times)),
                                "first_call_s": first, "repeats": args.repeats,
                                "ratio_to_200ms_target": med / TARGET_MS}
        atomic_write_json(out, results)
    print(f"{'planner/size':22s} {'median ms':>10s} {'min ms':>8s} {'x target':>9s}")
    for key, r in results["runs"].items():
        print(f"{key:22s} {r['median_ms']:10.1f} {r['min_ms']:8.1f} {r['ratio_to_200ms_target']:9.2f}")
    print(f"device: {results['machine']['device']} of {results['machine']['devices']}, "
          f"{results['machine']['cpu_count']} CPUs")
    return 0


if __name__ == "__main__":
    from diffproj import configure_cpu

    configure_cpu()  # before the first JAX computation
    sys.exit(main())
