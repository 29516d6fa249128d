"""Planner-mode convergence: the share of samples with c_res <= 1e-2 (and 1e-3) after the
planner's projection, float32, batch 1000, built-in dense four-lane scene, default grid.

    python benchmarks/planner_residual_share.py [--out benchmarks/results/planner_residual_share.json]

Variants: the default (100 iterations, penalty ramp (0.01, 100)), 1000 iterations, and
other ramps. Not a timing benchmark; about a minute on 2 cores. Results are written
atomically after every variant.
"""

from __future__ import annotations

import argparse
import sys


VARIANTS = {
    "default (100 it, ramp (0.01, 100))": {},
    "1000 it": {"iterations": 1000},
    "ramp (0.1, 100)": {"rho_growth": (0.1, 100.0)},
    "ramp (0.01, 1000)": {"rho_growth": (0.01, 1000.0)},
    "ramp (1, 1000)": {"rho_growth": (1.0, 1000.0)},
    "ramp (0.1, 1000)": {"rho_growth": (0.1, 1000.0)},
}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=1000)
    ap.add_argument("--scene", default="four-lane-dense")
    ap.add_argument("--out", default="benchmarks/results/planner_residual_share.json")
    args = ap.parse_args(argv)
    import numpy as np

    from diffproj.behaviour import default_grid
    from diffproj.config import PlannerConfig, ProjectionConfig
    from diffproj.io import atomic_write_json
    from diffproj.planner import Planner
    from diffproj.scene_json import builtin_scenes

    spec = next(s for s in builtin_scenes() if s.name == args.scene)
    p = default_grid(spec.scene, args.batch).astype(np.float32)
    rows = {}
    for name, kw in VARIANTS.items():
        cfg = ProjectionConfig().updated(**{"iterations": 100, **kw})
        out = Planner(PlannerConfig(projection=cfg)).plan(spec.scene, p, name=spec.name)
        res = np.asarray(out.residual.total)
        rows[name] = {"share_le_1e-2": float(np.mean(res <= 1e-2)), "share_le_1e-3": float(np.mean(res <= 1e-3)),
                      "median_c_res": float(np.median(res))}
        print(f"{name:36s} c_res <= 1e-2: {100 * rows[name]['share_le_1e-2']:5.1f} %  median {rows[name]['median_c_res']:.2f}",
              flush=True)
        atomic_write_json(args.out, {"batch": args.batch, "scene": args.scene, "dtype": "float32", "variants": rows})
    return 0


if __name__ == "__main__":
    from diffproj import configure_cpu

    configure_cpu()  # before the first JAX computation
    sys.exit(main())
