"""Is planner-mode convergence a solver limit? Ipopt, cold-started at the same xi*, on the
samples the planner's projection leaves infeasible and on some it solves.

    python benchmarks/planner_residual_ipopt.py [--samples 120] [--solved 39] [--out benchmarks/results/planner_residual_ipopt.json]

Built-in dense four-lane scene, the default grid of 1000 behavioural inputs, the planner's
projection (float32, 100 iterations, planner mode). Then, in float64, Ipopt (the
reference's exact local solver, ``reference.ipopt``) from xi* of ``--samples`` random
samples with c_res > 1e-2 and of up to ``--solved`` with c_res <= 1e-2. Not a timing
benchmark: about 20 minutes, 7 s per sample on 2 cores (Ipopt is capped at 20 s per problem). Results
are written after every solve, atomically, and a rerun with the same settings and --out
resumes. At the end it estimates, by the two strata, the share of all 1000 inputs from
which Ipopt reaches a feasible point, with a conservative 95 % upper bound (each
stratum's Wilson upper bound, weighted by its size).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=120)
    ap.add_argument("--solved", type=int, default=39, help="how many of the samples the projection solves")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="benchmarks/results/planner_residual_ipopt.json")
    args = ap.parse_args(argv)
    import jax
    import jax.numpy as jnp
    import numpy as np

    from diffproj.behaviour import default_grid
    from diffproj.bench.summary import wilson_interval
    from diffproj.config import PlannerConfig, ProjectionConfig
    from diffproj.io import atomic_write_json
    from diffproj.planner import Planner
    from diffproj.scene_json import builtin_scenes
    from reference.ipopt import ipopt_verdict, solve_projection_ipopt

    spec = next(s for s in builtin_scenes() if s.name == "four-lane-dense")
    p = jnp.asarray(default_grid(spec.scene, 1000).astype(np.float32))
    solver = Planner(PlannerConfig(projection=ProjectionConfig().updated(iterations=100, history=False))).solver
    scene = spec.scene.astype(jnp.float32)
    xi_star = jax.jit(jax.vmap(lambda pp: solver.qp.solve(pp, scene.ego)))(p)
    c_res = np.asarray(jax.jit(jax.vmap(lambda x: solver.run(x, scene).history.total[-1]))(xi_star))
    rng = np.random.default_rng(args.seed)
    unsolved = rng.choice(np.flatnonzero(c_res > 1e-2), min(args.samples, int(np.sum(c_res > 1e-2))), replace=False)
    solved = np.flatnonzero(c_res <= 1e-2)[:args.solved]
    settings = {"scene": spec.name, "batch": 1000, "iterations": 100, "seed": args.seed,
                "unsolved_indices": [int(i) for i in unsolved], "solved_indices": [int(i) for i in solved]}
    result = {**settings, "share_le_1e-2": float(np.mean(c_res <= 1e-2)), "samples": []}
    out = Path(args.out)
    if out.exists():
        old = json.loads(out.read_text())
        if all(old.get(k) == v for k, v in settings.items()):
            result["samples"] = old.get("samples", [])  # resume
    done = {(s["group"], s["index"]) for s in result["samples"]}
    for group, indices in (("admm_unsolved", unsolved), ("admm_solved", solved)):
        for i in indices:
            if (group, int(i)) in done:
                continue
            r = solve_projection_ipopt(np.asarray(xi_star[i], np.float64), spec.scene, solver.config,
                                       max_wall_time_s=20.0)
            result["samples"].append({"group": group, "index": int(i), "admm_c_res": float(c_res[i]),
                                      "ipopt_verdict": ipopt_verdict(r), "ipopt_max_violation": float(r.max_violation),
                                      "ipopt_objective": float(r.objective)})
            atomic_write_json(args.out, result)
    share = result["share_le_1e-2"]
    estimate, upper = 0.0, 0.0  # by strata, weighted by their shares of the 1000 inputs
    for group, weight in (("admm_unsolved", 1.0 - share), ("admm_solved", share)):
        rows = [s for s in result["samples"] if s["group"] == group]
        feasible = sum(s["ipopt_max_violation"] <= 1e-3 for s in rows)
        verdicts = {v: sum(s["ipopt_verdict"] == v for s in rows) for v in sorted({s["ipopt_verdict"] for s in rows})}
        print(f"{group}: Ipopt feasible (violation <= 1e-3) on {feasible} of {len(rows)}; verdicts {verdicts}")
        if rows:
            estimate += weight * feasible / len(rows)
            upper += weight * wilson_interval(feasible, len(rows))[1]
    print(f"planner-mode share c_res <= 1e-2: {100 * share:.1f} %")
    result["ipopt_feasible_share_estimate"] = estimate
    result["ipopt_feasible_share_upper95"] = upper
    atomic_write_json(args.out, result)
    print(f"share of all inputs from which Ipopt reaches feasibility: {100 * estimate:.1f} % "
          f"(conservative 95 % upper bound {100 * upper:.1f} %)")
    return 0


if __name__ == "__main__":
    from diffproj import configure_cpu

    configure_cpu()  # before the first JAX computation
    sys.exit(main())
