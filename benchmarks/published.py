"""The projection against the published code's, timed in one run on the same scene and inputs.

    python benchmarks/published.py --repo PATH [--rounds 3] [--repeats 10] [--batch 1000]
                                   [--iterations 100] [--out benchmarks/results/published.json]

``PATH`` is a checkout of the published code (https://github.com/jatan12/DiffProj); it is
imported from there, never copied. Each round starts two fresh processes one after the other:
the published projection (``expert_mpc/expert_grid.py``, ``batch_opt_nonhol.compute_projection``,
float32, JAX's defaults) and diffproj's (``project_batch`` in planner mode, float32, the host
devices of ``configure_cpu``), both on the built-in ``four-lane-dense`` scene with the published
grid of behavioural inputs (v_des +- 16 m/s x 50 offsets, 1000 samples) and the same iteration
count. Each process compiles first (timed apart) and then times ``--repeats`` calls, each
blocked until JAX has finished; the round's ratio is published median / diffproj median. The
results are written after every process (atomically).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
from pathlib import Path

from timing import time_calls, time_once  # benchmarks/timing.py

HERE = Path(__file__).resolve().parent


def _scene():
    from diffproj.scene_json import builtin_scenes

    return next(s for s in builtin_scenes() if s.name == "four-lane-dense").scene


def published_worker(repo: Path, batch: int, iterations: int, repeats: int) -> dict:
    """Time the published projection; its solver fixes the batch at 1000 samples."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    sys.path.insert(0, str(repo))
    from expert_mpc.expert_grid import batch_opt_nonhol  # the published code, from the checkout

    solver = batch_opt_nonhol(iterations)
    if solver.num_batch != batch:
        raise SystemExit(f"published.py: the published solver's batch is {solver.num_batch}, not --batch {batch}")
    scene = _scene()
    ego = np.asarray(scene.ego, dtype=np.float64)
    obs = np.asarray(scene.obstacles, dtype=np.float64)
    lower, upper = (float(v) for v in np.asarray(scene.lanes))
    v_des = float(np.asarray(scene.v_des))
    initial_state = jnp.asarray([0.0, 0.0, ego[0], ego[1], ego[2], ego[3]], jnp.float32)
    x_obs, y_obs = solver.compute_obs_trajectories(*(jnp.asarray(obs[:, i], jnp.float32) for i in range(4)), 0.0, 0.0)
    inputs = solver.sampling_param(lower, upper, None, None, v_des)
    c_x_bar, c_y_bar = solver.compute_x_guess(initial_state, inputs)
    n, num = solver.nvar, solver.num
    args = (initial_state, jnp.zeros((batch, n)), jnp.zeros((batch, n)), x_obs, y_obs, c_x_bar, c_y_bar, lower, upper,
            jnp.zeros((batch, num)), 18.0 * jnp.ones((batch, num)), jnp.zeros((batch, num)), 30.0 * jnp.ones((batch, num)),
            jnp.zeros((batch, 2 * num)))  # the start values of the published policy_grid.py
    _, first_s = time_once(solver.compute_projection, *args)
    times = time_calls(solver.compute_projection, *args, repeats=repeats)
    out = solver.compute_projection(*args)
    return {"first_call_s": first_s, "median_ms": 1e3 * statistics.median(times), "min_ms": 1e3 * min(times),
            "dtype": str(out[0].dtype), "devices": len(jax.devices()),
            "final_residual_median": float(jnp.median(out[14]))}


def diffproj_worker(batch: int, iterations: int, repeats: int) -> dict:
    from diffproj import configure_cpu

    configure_cpu()
    import jax
    import jax.numpy as jnp
    import numpy as np

    from diffproj.behaviour import default_grid
    from diffproj.config import ProjectionConfig
    from diffproj.projection import ProjectionSolver, project_batch
    from diffproj.qp import BehaviouralQP

    scene64 = _scene()
    scene = scene64.astype("float32")
    grid = default_grid(scene64, batch)  # v_des +- 16 m/s x offsets across the lane bounds: the published grid
    if grid.shape[0] != batch:
        raise SystemExit(f"published.py: the published grid has {grid.shape[0]} samples, not --batch {batch}")
    solver = ProjectionSolver(ProjectionConfig().updated(iterations=iterations, history=False))
    xi_star = BehaviouralQP().solve(jnp.asarray(grid, jnp.float32), scene.ego)
    fn = jax.jit(lambda x, s: project_batch(solver, x, s))
    compiled, compile_s = time_once(fn.lower(xi_star, scene).compile)
    jax.block_until_ready(compiled(xi_star, scene))
    times = time_calls(compiled, xi_star, scene, repeats=repeats)
    out = compiled(xi_star, scene)
    return {"first_call_s": compile_s, "median_ms": 1e3 * statistics.median(times), "min_ms": 1e3 * min(times),
            "dtype": str(out.xi.dtype), "devices": len(jax.devices()),
            "final_residual_median": float(np.median(np.asarray(out.history.total)[:, -1]))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repo", type=Path, required=True, help="a checkout of github.com/jatan12/DiffProj")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--batch", type=int, default=1000)
    ap.add_argument("--iterations", type=int, default=100)
    ap.add_argument("--out", type=Path, default=HERE / "results" / "published.json")
    ap.add_argument("--worker", choices=["published", "diffproj"], help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        if args.worker == "published":
            result = published_worker(args.repo, args.batch, args.iterations, args.repeats)
        else:
            result = diffproj_worker(args.batch, args.iterations, args.repeats)
        print(json.dumps(result))
        return 0
    if not (args.repo / "expert_mpc" / "expert_grid.py").is_file():
        print(f"published.py: --repo {args.repo}: no expert_mpc/expert_grid.py there (a checkout of "
              "github.com/jatan12/DiffProj is needed)", file=sys.stderr)
        return 2
    if min(args.rounds, args.repeats, args.batch, args.iterations) < 1:
        print("published.py: --rounds, --repeats, --batch and --iterations must be >= 1", file=sys.stderr)
        return 2
    from diffproj.io import atomic_write_json

    results = {"machine": {"platform": platform.platform(), "processor": platform.processor(),
                           "cpu_count": os.cpu_count(), "python": sys.version.split()[0]},
               "batch": args.batch, "iterations": args.iterations, "repeats": args.repeats,
               "scene": "four-lane-dense", "rounds": []}
    for r in range(args.rounds):
        row = {}
        results["rounds"].append(row)
        for worker in ("published", "diffproj"):
            cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", worker, "--repo", str(args.repo),
                   "--batch", str(args.batch), "--iterations", str(args.iterations), "--repeats", str(args.repeats)]
            done = subprocess.run(cmd, capture_output=True, text=True)
            if done.returncode != 0:
                print(f"published.py: the {worker} process failed:\n{done.stderr[-2000:]}", file=sys.stderr)
                return 3
            row[worker] = json.loads(done.stdout.strip().splitlines()[-1])
            atomic_write_json(args.out, results)
        row["ratio"] = row["published"]["median_ms"] / row["diffproj"]["median_ms"]
        atomic_write_json(args.out, results)
        print(f"round {r + 1}: published {row['published']['median_ms']:.1f} ms, diffproj "
              f"{row['diffproj']['median_ms']:.1f} ms, ratio {row['ratio']:.1f}")
    ratios = [row["ratio"] for row in results["rounds"]]
    results["ratio_median"] = statistics.median(ratios)
    atomic_write_json(args.out, results)
    print(f"ratio published / diffproj: median {results['ratio_median']:.1f} (rounds {', '.join(f'{x:.1f}' for x in ratios)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
