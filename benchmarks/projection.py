"""Projection benchmark: batch x iterations, float32 and float64, compile time apart.

    python benchmarks/projection.py [--batches 100 1000 5000] [--iterations 100] [--no-history]
                                    [--chunk-size 0] [--repeats 10]
                                    [--out benchmarks/results/projection.json]

Each configuration is compiled once (timed separately), then run ``--repeats`` times with
``block_until_ready``; the median and min are reported. Results are written after every
configuration (atomically), and a re-run skips configurations already in the output file
unless ``--fresh`` is given. The scene is the built-in dense four-lane scene (10 obstacles);
behavioural inputs come from the default grid. Speed ratios are taken within this run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
from pathlib import Path

from timing import time_calls, time_once  # benchmarks/timing.py


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", type=int, nargs="+", default=[100, 1000, 5000])
    ap.add_argument("--iterations", type=int, default=100)
    ap.add_argument("--dtypes", nargs="+", default=["float32", "float64"], choices=["float32", "float64"])
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--scene", default="four-lane-dense")
    ap.add_argument("--out", default="benchmarks/results/projection.json")
    ap.add_argument("--fresh", action="store_true", help="ignore results already in --out")
    ap.add_argument("--no-history", action="store_true",
                    help="planner mode: ProjectionConfig().updated(history=False), as the driving planners run it")
    ap.add_argument("--chunk-size", type=int, default=0,
                    help="ExecutionConfig.chunk_size: all iterations on chunks of this many samples (0: the whole batch)")
    args = ap.parse_args(argv)
    if args.chunk_size < 0:
        print("projection.py: --chunk-size must be >= 0", file=sys.stderr)
        return 2

    import jax

    jax.config.update("jax_enable_x64", True)  # float64 available; float32 runs stay float32
    import jax.numpy as jnp
    import numpy as np
    from tqdm import tqdm

    from diffproj.behaviour import default_grid
    from diffproj.config import ProjectionConfig
    from diffproj.io import atomic_write_json
    from diffproj.projection import ProjectionSolver, project_batch
    from diffproj.qp import BehaviouralQP
    from diffproj.scene_json import builtin_scenes

    out_path = Path(args.out)
    results = {} if args.fresh or not out_path.exists() else json.loads(out_path.read_text())
    results.setdefault("runs", {})
    results["machine"] = {"platform": platform.platform(), "processor": platform.processor(),
                          "cpu_count": os.cpu_count(), "jax": jax.__version__,
                          "device": str(jax.devices()[0]), "devices": len(jax.devices()),
                          "python": sys.version.split()[0]}
    spec = next(s for s in builtin_scenes() if s.name == args.scene)
    solver = ProjectionSolver(ProjectionConfig().updated(iterations=args.iterations, history=not args.no_history,
                                                         chunk_size=args.chunk_size))
    qp = BehaviouralQP()
    todo = [(b, d) for d in args.dtypes for b in args.batches]
    for batch, dtype in tqdm(todo, desc="projection benchmark", file=sys.stderr):
        key = (f"{dtype}/batch{batch}/iter{args.iterations}" + ("/planner-mode" if args.no_history else "")
               + (f"/chunk{args.chunk_size}" if args.chunk_size else ""))
        if key in results["runs"]:
            continue
        grid = default_grid(spec.scene, batch)
        reps = int(np.ceil(batch / grid.shape[0]))
        p = jnp.asarray(np.tile(grid, (reps, 1))[:batch], dtype)
        scene = spec.scene.astype(dtype)
        xi_star = qp.solve(p, scene.ego)
        fn = jax.jit(lambda x, s: project_batch(solver, x, s))
        compiled, compile_s = time_once(fn.lower(xi_star, scene).compile)
        jax.block_until_ready(compiled(xi_star, scene))  # warm-up
        times = time_calls(compiled, xi_star, scene, repeats=args.repeats)
        med = float(np.median(times))
        results["runs"][key] = {
            "dtype": dtype, "batch": batch, "iterations": args.iterations, "scene": args.scene,
            "compile_s": compile_s, "run_median_s": med, "run_min_s": float(np.min(times)),
            "per_iteration_ms": 1000 * med / max(args.iterations, 1),
            "per_sample_iteration_us": 1e6 * med / max(args.iterations, 1) / batch,
            "repeats": args.repeats,
        }
        atomic_write_json(out_path, results)
    runs = results["runs"]
    ratios = {}
    for dtype in args.dtypes:
        base = runs.get(f"{dtype}/batch{args.batches[0]}/iter{args.iterations}")
        for b in args.batches[1:]:
            r = runs.get(f"{dtype}/batch{b}/iter{args.iterations}")
            if base and r:
                ratios[f"{dtype}: batch{b} / batch{args.batches[0]}"] = r["run_median_s"] / base["run_median_s"]
    for b in args.batches:
        r32 = runs.get(f"float32/batch{b}/iter{args.iterations}")
        r64 = runs.get(f"float64/batch{b}/iter{args.iterations}")
        if r32 and r64:
            ratios[f"batch{b}: float64 / float32"] = r64["run_median_s"] / r32["run_median_s"]
    results["ratios"] = ratios
    atomic_write_json(out_path, results)
    print(f"{'run':32s} {'compile s':>10s} {'median ms':>10s} {'ms/iter':>8s}")
    for key, r in sorted(runs.items()):
        print(f"{key:32s} {r['compile_s']:10.2f} {1000 * r['run_median_s']:10.1f} {r['per_iteration_ms']:8.3f}")
    for k, v in ratios.items():
        print(f"ratio {k}: {v:.2f}")
    return 0


if __name__ == "__main__":
    from diffproj import configure_cpu

    configure_cpu()  # before the first JAX computation
    sys.exit(main())
