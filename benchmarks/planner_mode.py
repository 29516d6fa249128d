"""Planner mode against the full-history projection, measured side by side in one process.

    python benchmarks/planner_mode.py [--batch 1000] [--iterations 100] [--rounds 5]
                                      [--out benchmarks/results/planner_mode.json]

float32, the built-in dense four-lane scene (10 obstacles), default grid inputs. Each
variant is compiled first (timed apart); then the variants are timed in alternation,
``--rounds`` rounds of ``--repeats`` calls each, so that machine load affects both alike.
Reported: median and min ms per call, and the ratio of the medians. Results are written
atomically after every round.
"""

from __future__ import annotations

import argparse
import sys

from timing import time_calls, time_once  # benchmarks/timing.py


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=1000)
    ap.add_argument("--iterations", type=int, default=100)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--scene", default="four-lane-dense")
    ap.add_argument("--out", default="benchmarks/results/planner_mode.json")
    args = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp
    import numpy as np

    from diffproj.behaviour import default_grid
    from diffproj.config import ProjectionConfig
    from diffproj.io import atomic_write_json
    from diffproj.projection import ProjectionSolver, project_batch
    from diffproj.qp import BehaviouralQP
    from diffproj.scene_json import builtin_scenes

    spec = next(s for s in builtin_scenes() if s.name == args.scene)
    scene = spec.scene.astype(jnp.float32)
    p = jnp.asarray(default_grid(spec.scene, args.batch), jnp.float32)
    xs = jax.vmap(lambda pp: BehaviouralQP().solve(pp, scene.ego))(p)
    variants = {"full history": True, "planner mode (final residual only)": False}
    fns, out = {}, {"batch": args.batch, "iterations": args.iterations, "dtype": "float32",
                    "scene": args.scene, "variants": {}}
    for name, history in variants.items():
        solver = ProjectionSolver(ProjectionConfig().updated(iterations=args.iterations, history=history))
        fn = jax.jit(lambda x, solver=solver: project_batch(solver, x, scene))
        res, first_s = time_once(fn, xs)
        out["variants"][name] = {"compile_s": first_s, "times_ms": [],
                                 "final_residual_share_le_1e-2": float(np.mean(np.asarray(res.residual.total) <= 1e-2))}
        fns[name] = fn
    for _ in range(args.rounds):
        for name, fn in fns.items():
            out["variants"][name]["times_ms"] += [1e3 * t for t in time_calls(fn, xs, repeats=args.repeats)]
        for v in out["variants"].values():
            v["median_ms"] = float(np.median(v["times_ms"]))
            v["min_ms"] = float(np.min(v["times_ms"]))
        names = list(variants)
        out["ratio_planner_to_full"] = out["variants"][names[1]]["median_ms"] / out["variants"][names[0]]["median_ms"]
        atomic_write_json(args.out, out)
    for name, v in out["variants"].items():
        print(f"{name:36s} median {v['median_ms']:7.1f} ms  min {v['min_ms']:7.1f} ms  "
              f"share c_res <= 1e-2: {v['final_residual_share_le_1e-2']:.3f}")
    print(f"ratio (planner mode / full history): {out['ratio_planner_to_full']:.3f}")
    return 0


if __name__ == "__main__":
    from diffproj import configure_cpu

    configure_cpu()  # before the first JAX computation
    sys.exit(main())
