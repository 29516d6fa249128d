"""How far is the batched JAX solver from exact solvers?  ``python -m reference.compare``

For every scene (the built-in suite of reference/suite.py, or ``--scenes FILE.json``) and
each of its behavioural inputs:
  * QP: JAX vs OSQP and vs Clarabel (solution distance, objective gap, time per problem);
  * obstacle-free scenes: JAX projection vs the Clarabel SOCP (certified global optimum);
  * every scene: JAX projection vs Ipopt cold-started at the QP output (objective gap;
    which one is better and by how much) and Ipopt warm-started at the JAX answer (how far
    Ipopt moves it: small means JAX ended near a local optimum).
Prints median / p95 / max per comparison and the throughput ratio of the batched JAX
solver against the reference solving one problem at a time. Exit status 1 names the
scenes that broke an agreement tolerance (reference/tolerances in the module below).
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

import numpy as np

# Agreement tolerances of this tool (see docs/convergence.md for the measurements behind
# them). QP distances use diffproj.tolerances per dtype.
OBSTACLE_FREE_OBJECTIVE_GAP = 1e-3  # relative to Clarabel's optimum
OBSTACLE_FREE_VIOLATION = 1e-3  # max constraint violation of the JAX answer (m, m/s, m/s^2)
WARM_START_MOVE = 1e-2  # Ipopt warm-started at a converged JAX answer moves it by <= this (relative)
NONCONVEX_OBJECTIVE_RATIO = 1.05  # JAX objective <= 1.05 x Ipopt cold start ...
NONCONVEX_FRACTION = 0.90  # ... on at least this fraction of the samples Ipopt solved


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b)) / max(1.0, float(np.max(np.abs(b)))))


def _stats(values: list[float]) -> dict[str, float | int]:
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], dtype=np.float64)
    if v.size == 0:
        return {"count": 0}
    return {"count": int(v.size), "median": float(np.median(v)), "p95": float(np.percentile(v, 95)),
            "max": float(np.max(v))}


def _behaviours_for(spec, samples: int, seed: int) -> np.ndarray:
    if spec.behaviour is not None:
        return spec.behaviour
    from diffproj.behaviour import default_grid

    grid = default_grid(spec.scene, 200)
    rng = np.random.default_rng(seed)
    return grid[rng.choice(grid.shape[0], size=min(samples, grid.shape[0]), replace=False)]


def compare_scene(spec, *, iterations: int, dtype: str, samples: int, seed: int,
                  max_wall_time_s: float, config=None) -> dict[str, Any]:
    """All comparisons for one scene; returns a JSON-ready record."""
    import jax
    import jax.numpy as jnp

    from diffproj.config import ProjectionConfig
    from diffproj.projection import ProjectionSolver, project_batch
    from diffproj.qp import BehaviouralQP
    from diffproj.tolerances import tolerances_for
    from verify.kkt import projection_constraints

    from .ipopt import solve_projection_ipopt
    from .qp import solve_qp_reference
    from .socp import solve_projection_socp

    config = config or ProjectionConfig(iterations=iterations)
    tol = tolerances_for(dtype)
    qp = BehaviouralQP()
    solver = ProjectionSolver(config)
    p_np = _behaviours_for(spec, samples, seed)
    p = jnp.asarray(p_np, dtype)
    scene = spec.scene.astype(dtype)

    qp_fn = jax.jit(lambda pp: qp.solve(pp, scene.ego)).lower(p).compile()
    xi_star = jax.block_until_ready(qp_fn(p))
    t0 = time.perf_counter()
    jax.block_until_ready(qp_fn(p))
    jax_qp_time = (time.perf_counter() - t0) / p.shape[0]
    proj_fn = jax.jit(lambda x: project_batch(solver, x, scene)).lower(xi_star).compile()
    state = jax.block_until_ready(proj_fn(xi_star))
    t0 = time.perf_counter()
    jax.block_until_ready(proj_fn(xi_star))
    jax_proj_time = (time.perf_counter() - t0) / p.shape[0]

    xi_star64 = np.asarray(xi_star, np.float64)
    xi_jax = np.asarray(state.xi, np.float64)
    residual = np.asarray(state.history.total[:, -1], np.float64)
    obstacle_free = float(np.sum(spec.scene.mask)) == 0
    rec: dict[str, Any] = {"batch": int(p.shape[0]), "obstacles": int(np.sum(spec.scene.mask)),
                           "obstacle_free": obstacle_free, "jax_qp_time_s": jax_qp_time,
                           "jax_projection_time_s": jax_proj_time, "samples": [], "failures": []}
    for j in range(p.shape[0]):
        s: dict[str, Any] = {"index": j, "behaviour": [float(v) for v in p_np[j]],
                             "jax_residual": float(residual[j])}
        obj_jax = 0.5 * float(np.sum((xi_jax[j] - xi_star64[j]) ** 2))
        s["jax_objective"] = obj_jax
        s["jax_violation"] = projection_constraints(xi_jax[j], spec.scene, config).max_violation
        # ---- QP
        for name in ("OSQP", "CLARABEL"):
            ref = solve_qp_reference(p_np[j], np.asarray(spec.scene.ego), name)
            key = name.lower()
            if not ref.success:
                s[f"qp_{key}"] = {"status": ref.status}
                rec["failures"].append(f"QP {name} failed: {ref.status}")
                continue
            dist = _rel(xi_star64[j], ref.xi)
            s[f"qp_{key}"] = {"distance": dist, "time_s": ref.solve_time_s, "status": ref.status}
            if dist > tol.qp_solution:
                rec["failures"].append(f"QP vs {name}: sample {j} distance {dist:.2e} > {tol.qp_solution:.0e}")
        # ---- obstacle-free: certified optimum
        if obstacle_free and config.v_min == 0:
            soc = solve_projection_socp(xi_star64[j], spec.scene, config)
            if soc.success:
                gap = (obj_jax - soc.objective) / max(soc.objective, 1e-9)
                s["socp"] = {"distance": _rel(xi_jax[j], soc.xi), "objective_gap": gap,
                             "objective": soc.objective, "time_s": soc.solve_time_s}
                if gap > OBSTACLE_FREE_OBJECTIVE_GAP or s["jax_violation"] > OBSTACLE_FREE_VIOLATION:
                    rec["failures"].append(f"obstacle-free sample {j}: objective gap {gap:.2e}, "
                                           f"violation {s['jax_violation']:.2e}")
            else:
                s["socp"] = {"status": soc.status}
                rec["failures"].append(f"Clarabel SOCP failed: {soc.status}")
        # ---- non-convex: Ipopt cold and warm
        cold = solve_projection_ipopt(xi_star64[j], spec.scene, config, max_wall_time_s=max_wall_time_s)
        warm = solve_projection_ipopt(xi_star64[j], spec.scene, config, xi0=xi_jax[j],
                                      max_wall_time_s=max_wall_time_s)
        s["ipopt_cold"] = {"objective": cold.objective, "success": cold.success, "status": cold.status,
                           "iterations": cold.iterations, "time_s": cold.wall_time_s,
                           "violation": cold.max_violation, "distance": _rel(xi_jax[j], cold.xi)}
        s["ipopt_warm"] = {"objective": warm.objective, "success": warm.success, "status": warm.status,
                           "iterations": warm.iterations, "time_s": warm.wall_time_s,
                           "move": _rel(warm.xi, xi_jax[j])}
        jax_ok = s["jax_residual"] <= tol.projection_residual
        s["jax_converged"] = jax_ok
        if cold.success:
            ratio = obj_jax / max(cold.objective, 1e-9)
            s["objective_ratio"] = ratio
            s["better"] = ("jax" if jax_ok and obj_jax < cold.objective - 1e-9 else
                           "ipopt" if not jax_ok or obj_jax > cold.objective + 1e-9 else "tie")
        if jax_ok and warm.success and s["ipopt_warm"]["move"] > WARM_START_MOVE:
            rec["failures"].append(f"sample {j}: Ipopt moved the converged JAX answer by "
                                   f"{s['ipopt_warm']['move']:.2e} > {WARM_START_MOVE:.0e}")
        rec["samples"].append(s)
    return rec


def summarise(records: dict[str, dict]) -> dict[str, Any]:
    """Median / p95 / max per comparison, over all samples of all scenes."""
    samples = [s for r in records.values() for s in r["samples"]]
    out: dict[str, Any] = {"scenes": len(records), "samples": len(samples)}
    jax_qp = np.median([r["jax_qp_time_s"] for r in records.values()]) if records else float("nan")
    jax_pr = np.median([r["jax_projection_time_s"] for r in records.values()]) if records else float("nan")
    for key in ("qp_osqp", "qp_clarabel"):
        rows = [s[key] for s in samples if "distance" in s.get(key, {})]
        t = _stats([x["time_s"] for x in rows])
        out[key] = {"distance": _stats([x["distance"] for x in rows]), "time_s": t,
                    "jax_time_s": float(jax_qp),
                    "throughput_ratio": (t.get("median", float("nan")) / jax_qp) if rows else None}
    rows = [s["socp"] for s in samples if "objective_gap" in s.get("socp", {})]
    t = _stats([x["time_s"] for x in rows])
    out["socp"] = {"distance": _stats([x["distance"] for x in rows]),
                   "objective_gap": _stats([x["objective_gap"] for x in rows]),
                   "jax_violation": _stats([s["jax_violation"] for s in samples if "objective_gap" in s.get("socp", {})]),
                   "time_s": t, "jax_time_s": float(jax_pr),
                   "throughput_ratio": (t.get("median", float("nan")) / jax_pr) if rows else None}
    solved = [s for s in samples if s["ipopt_cold"]["success"]]
    good = [s for s in solved if s["jax_converged"] and s["objective_ratio"] <= NONCONVEX_OBJECTIVE_RATIO]
    t = _stats([s["ipopt_cold"]["time_s"] for s in samples])
    out["ipopt"] = {
        "cold_success": len(solved), "jax_converged": sum(s["jax_converged"] for s in samples),
        "objective_ratio": _stats([s.get("objective_ratio") for s in solved]),
        "objective_gap_percent": _stats([100 * (s["objective_ratio"] - 1) for s in solved]),
        "fraction_within_5_percent": (len(good) / len(solved)) if solved else None,
        "jax_better": sum(s.get("better") == "jax" for s in solved),
        "ipopt_better": sum(s.get("better") == "ipopt" for s in solved),
        "ipopt_cold_violation": _stats([s["ipopt_cold"]["violation"] for s in solved]),
        "jax_violation": _stats([s["jax_violation"] for s in samples]),
        "warm_move": _stats([s["ipopt_warm"]["move"] for s in samples if s["jax_converged"]]),
        "time_s": t, "jax_time_s": float(jax_pr),
        "throughput_ratio": t.get("median", float("nan")) / jax_pr if samples else None,
    }
    return out


def _print_summary(summary: dict[str, Any]) -> None:
    def row(name, stats, unit=""):
        if not stats.get("count"):
            return f"  {name:26s} (none)"
        return (f"  {name:26s} median {stats['median']:10.3e}  p95 {stats['p95']:10.3e}  "
                f"max {stats['max']:10.3e} {unit}")

    def throughput(s, what):
        if s["throughput_ratio"] is not None:
            print(f"  JAX batched time per {what} {s['jax_time_s']:.3e} s -> throughput ratio "
                  f"{s['throughput_ratio']:.0f}x")

    print(f"scenes: {summary['scenes']}, samples: {summary['samples']}")
    for key, title in (("qp_osqp", "QP: JAX vs OSQP"), ("qp_clarabel", "QP: JAX vs Clarabel")):
        s = summary[key]
        print(title)
        print(row("solution distance (rel)", s["distance"]))
        print(row("reference time per QP", s["time_s"], "s"))
        throughput(s, "QP")
    s = summary["socp"]
    print("Obstacle-free projection: JAX vs Clarabel SOCP (global optimum)")
    for label, key in (("solution distance (rel)", "distance"), ("objective gap (rel)", "objective_gap"),
                       ("JAX constraint violation", "jax_violation")):
        print(row(label, s[key]))
    print(row("reference time per problem", s["time_s"], "s"))
    throughput(s, "projection")
    s = summary["ipopt"]
    print("Projection with obstacles: JAX vs Ipopt")
    print(f"  Ipopt cold start solved {s['cold_success']} of {summary['samples']}; "
          f"JAX converged (c_res <= tol) on {s['jax_converged']}")
    print(row("objective gap JAX-Ipopt (%)", s["objective_gap_percent"]))
    frac = s["fraction_within_5_percent"]
    print(f"  JAX feasible and within 5 % of Ipopt's objective: "
          f"{'n/a' if frac is None else f'{100 * frac:.1f} %'}; JAX better on {s['jax_better']}, "
          f"Ipopt better on {s['ipopt_better']}")
    print(row("JAX constraint violation", s["jax_violation"]))
    print(row("Ipopt constraint violation", s["ipopt_cold_violation"]))
    print(row("Ipopt warm-start move (rel)", s["warm_move"]))
    print(row("Ipopt time per problem", s["time_s"], "s"))
    if s["throughput_ratio"] is not None:
        print(f"  throughput ratio (Ipopt one at a time / JAX batched): {s['throughput_ratio']:.0f}x")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m reference.compare", description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", help="scene file (shared JSON format); default: the built-in suite")
    ap.add_argument("--json", help="write per-sample records and the summary here (after every scene)")
    ap.add_argument("--iterations", type=int, default=1000,
                    help="JAX projection iterations (default 1000: the obstacle-free tolerance needs them)")
    ap.add_argument("--dtype", choices=("float32", "float64"), default="float64")
    ap.add_argument("--samples", type=int, default=4,
                    help="behavioural inputs per scene (built-in suite, or scenes that give none)")
    ap.add_argument("--max-wall-time", type=float, default=10.0, help="Ipopt time limit per solve (s)")
    ap.add_argument("--limit", type=int, default=None, help="only the first N scenes")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    from tqdm import tqdm

    from diffproj.io import atomic_write_json
    from diffproj.scene import SceneError, load_scenes

    from .suite import builtin_suite

    skipped: list[tuple[str, str]] = []
    if args.scenes:
        try:
            loaded = load_scenes(args.scenes, strict=False)
        except SceneError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        specs, skipped = loaded.specs, list(loaded.errors)
    else:
        specs = builtin_suite(samples_per_scene=args.samples)
    if args.limit is not None:
        specs = specs[: args.limit]
    for label, msg in skipped:
        print(f"skipped {label}: {msg}", file=sys.stderr)
    records: dict[str, dict] = {}
    failing: dict[str, list[str]] = {}
    for spec in tqdm(specs, desc="compare", unit="scene", file=sys.stderr, disable=args.quiet):
        try:
            rec = compare_scene(spec, iterations=args.iterations, dtype=args.dtype, samples=args.samples,
                                seed=args.seed, max_wall_time_s=args.max_wall_time)
        except (ValueError, FloatingPointError) as exc:  # a scene the tools cannot use
            skipped.append((spec.name, str(exc)))
            print(f"skipped {spec.name}: {exc}", file=sys.stderr)
            continue
        records[spec.name] = rec
        if rec["failures"]:
            failing[spec.name] = rec["failures"]
        if args.json:
            atomic_write_json(args.json, {"scenes": records, "skipped": skipped})
    summary = summarise(records)
    frac = summary["ipopt"]["fraction_within_5_percent"]
    if frac is not None and frac < NONCONVEX_FRACTION:
        failing["(all scenes)"] = [f"only {100 * frac:.1f} % of samples within 5 % of Ipopt "
                                   f"(needs {100 * NONCONVEX_FRACTION:.0f} %)"]
    if args.json:
        atomic_write_json(args.json, {"scenes": records, "skipped": skipped, "summary": summary,
                                      "failing": failing, "iterations": args.iterations, "dtype": args.dtype})
    _print_summary(summary)
    if skipped:
        print(f"{len(skipped)} scene(s) skipped: " + ", ".join(n for n, _ in skipped))
    if failing:
        print("FAILED agreement tolerances in: " + ", ".join(failing))
        for name, msgs in failing.items():
            for m in msgs[:3]:
                print(f"  {name}: {m}")
        return 1
    print("all agreement tolerances met")
    return 0


if __name__ == "__main__":
    sys.exit(main())
