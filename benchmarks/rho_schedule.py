"""Fixed rho against rho continuation (ProjectionConfig.rho_schedule), judged by Ipopt.

    python benchmarks/rho_schedule.py [--iterations 2000] [--out benchmarks/results/rho_schedule.json]

Problems: every third suite scene with obstacles (14 scenes x 4 behavioural inputs). For
each variant: fraction of problems with violation c_res <= 1e-3; fraction of the problems
Ipopt solved (cold start, 5 s limit) that are converged and within 5 % of Ipopt's cost;
median violation; median cost ratio to Ipopt. float64. Takes ~6 minutes on 2 cores.
"""

from __future__ import annotations

import argparse
import sys


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iterations", type=int, default=2000)
    ap.add_argument("--out", default="benchmarks/results/rho_schedule.json")
    args = ap.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np
    from tqdm import tqdm

    from diffproj.config import ProjectionConfig
    from diffproj.io import atomic_write_json
    from diffproj.projection import ProjectionSolver, project_batch
    from diffproj.qp import BehaviouralQP
    from reference.ipopt import solve_projection_ipopt
    from reference.suite import builtin_suite

    def fixed(r):
        return ProjectionConfig(iterations=args.iterations, rho_obstacle=r, rho_velocity=r,
                                rho_acceleration=r, rho_lane=r)

    variants = {
        "fixed rho 100": fixed(100.0),
        "fixed rho 30": fixed(30.0),
        "schedule 10-30-100-300-1000": ProjectionConfig(iterations=args.iterations,
                                                        rho_schedule=(0.1, 0.3, 1.0, 3.0, 10.0)),
        "schedule 30-100-300-1000-3000": ProjectionConfig(iterations=args.iterations,
                                                          rho_schedule=(0.3, 1.0, 3.0, 10.0, 30.0)),
    }
    specs = [s for s in builtin_suite(samples_per_scene=4) if s.scene.mask.sum() > 0][::3][:14]
    qp = BehaviouralQP()
    rows = {k: [] for k in variants}
    for spec in tqdm(specs, desc="rho schedule", file=sys.stderr):
        xs = qp.solve(jnp.asarray(spec.behaviour), jnp.asarray(spec.scene.ego))
        states = {k: project_batch(ProjectionSolver(c), xs, spec.scene) for k, c in variants.items()}
        for j in range(xs.shape[0]):
            ip = solve_projection_ipopt(np.asarray(xs[j]), spec.scene, ProjectionConfig(), max_wall_time_s=5.0)
            for k, st in states.items():
                rows[k].append((float(st.history.total[j, -1]), 0.5 * float(jnp.sum((st.xi[j] - xs[j]) ** 2)),
                                ip.objective if ip.success else float("nan")))
    out = {"iterations": args.iterations, "problems": len(rows["fixed rho 100"]), "variants": {}}
    for k, v in rows.items():
        v = np.asarray(v)
        conv = v[:, 0] <= 1e-3
        ok = ~np.isnan(v[:, 2])
        good = conv & ok & (v[:, 1] <= 1.05 * v[:, 2])
        out["variants"][k] = {"converged": float(conv.mean()), "converged_within_5pct_of_ipopt": float(good[ok].mean()),
                              "median_violation": float(np.median(v[:, 0])),
                              "median_cost_ratio": float(np.median(v[ok, 1] / np.maximum(v[ok, 2], 1e-9))),
                              "ipopt_solved": int(ok.sum())}
        r = out["variants"][k]
        print(f"{k:32s} converged {r['converged']:.2f}  converged & within 5 % of Ipopt {r['converged_within_5pct_of_ipopt']:.2f}"
              f"  median violation {r['median_violation']:.3g}  median cost ratio {r['median_cost_ratio']:.3f}")
    atomic_write_json(args.out, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
