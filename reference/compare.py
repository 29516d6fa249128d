"""How far is a batched projection solver from exact solvers?  ``python -m reference.compare``

For every scene (the built-in suite of reference/suite.py, or ``--scenes FILE.json``) and
each of its behavioural inputs:
  * QP: JAX against the independent QP built from its definition (reference.qp_independent:
    a wrong cost is caught), and against OSQP and Clarabel on the JAX QP's own matrices
    (reference.qp: the solution map, a second line);
  * obstacle-free scenes: the solver under test against the Clarabel SOCP (certified
    global optimum): objective gap and violation on every sample;
  * scenes with obstacles: Ipopt cold-started at the QP output xi* and warm-started at the
    solver's answer. The "multi-start reference" objective is the lower of the two
    successful solves; cold-only numbers are reported too.

The solver under test is ``--solver NAME`` (``diffproj-polish``, the default: the fixed
ADMM iterations then ``ProjectionSolver.polish``; ``diffproj``, ADMM only; ``diffproj-solve``;
``paper``) or
``--solver module:function`` following the protocol of reference/solvers.py
(docs/solver-plugins.md). Criteria (verify/tolerances_reference.py, diffproj/tolerances.py):
  * headline: among the obstacle samples Ipopt solved, the fraction where the solver
    converged (c_res <= projection_residual) with an objective <= IPOPT_OBJECTIVE_RATIO x
    the multi-start reference must be >= IPOPT_PASS_FRACTION; Ipopt solving none of them
    is a failure;
  * obstacle-free: SOCP objective gap <= SOCP_OBJECTIVE_GAP and violation <=
    PROJECTION_VIOLATION on every sample;
  * warm start: Ipopt moves converged answers by <= IPOPT_WARM_START_MOVE on at least
    IPOPT_WARM_START_FRACTION of them;
  * QP: distances within the dtype's qp_solution tolerance.
A scene infeasible at t = 0 is listed as such and left out of the criteria.

Exit status: 0 at least one scene was compared and every criterion held; 1 a criterion
failed; 2 bad input (flags, files, scenes: one line on stderr each) or nothing compared;
3 an internal error (traceback printed), a solver plug-in that raised or called
``sys.exit`` (named), or results that could not be written (one line).

``--json OUT``: replaces OUT when the run finishes. One JSON Lines record per scene goes,
as it finishes, to a temporary file next to OUT; at the end the summary is written
atomically to OUT.summary.json and the records are renamed to OUT, so a run that fails
leaves the previous OUT and its summary as they were. NaN/inf are written as null.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
import traceback
from collections import Counter
from typing import Any, Callable

import numpy as np

from verify import tolerances_reference as TOL

SCENE_DOC = "docs/scene-format.md"


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b)) / max(1.0, float(np.max(np.abs(b)))))


def _stats(values: list) -> dict[str, float | int]:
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


def _ipopt_record(res, verdict: str) -> dict[str, Any]:
    return {"objective": res.objective, "success": res.success, "verdict": verdict, "status": res.status,
            "iterations": res.iterations, "time_s": res.wall_time_s, "violation": res.max_violation}


def compare_scene(spec, *, iterations: int, dtype: str, samples: int, seed: int,
                  max_wall_time_s: float = TOL.IPOPT_MAX_WALL_TIME_S, max_iter: int = TOL.IPOPT_MAX_ITER,
                  config=None, solver: Callable | None = None) -> dict[str, Any]:
    """All comparisons for one scene; returns a JSON-ready record (``failures`` lists the
    per-scene criteria that failed). ``solver`` follows reference/solvers.py's protocol."""
    import jax
    import jax.numpy as jnp

    from diffproj.config import ProjectionConfig
    from diffproj.feasibility import start_conflicts
    from diffproj.qp import BehaviouralQP
    from diffproj.tolerances import tolerances_for
    from verify.kkt import projection_constraints

    from .ipopt import ipopt_verdict, solve_projection_ipopt
    from .qp import solve_qp_reference
    from .qp_independent import qp_cost, solve_qp_independent
    from .socp import solve_projection_socp
    from .solvers import diffproj_polish_solver

    config = config or ProjectionConfig(iterations=iterations)
    solver = solver or diffproj_polish_solver
    tol = tolerances_for(dtype)
    qp = BehaviouralQP()
    p_np = _behaviours_for(spec, samples, seed)
    p = jnp.asarray(p_np, dtype)
    scene = spec.scene

    qp_fn = jax.jit(lambda pp: qp.solve(pp, jnp.asarray(scene.ego, dtype)))
    xi_star = np.asarray(jax.block_until_ready(qp_fn(p)))
    t0 = time.perf_counter()
    jax.block_until_ready(qp_fn(p))
    jax_qp_time = (time.perf_counter() - t0) / p.shape[0]
    solver(xi_star, scene, iterations, config)  # warm-up: compilation is not timed
    t0 = time.perf_counter()
    xi_out, residual = solver(xi_star, scene, iterations, config)
    proj_time = (time.perf_counter() - t0) / p.shape[0]
    xi_out = np.asarray(xi_out, np.float64)
    residual = np.asarray(residual, np.float64).reshape(-1)
    if xi_out.shape != xi_star.shape or residual.shape != (xi_star.shape[0],):
        raise TypeError(f"solver returned xi {xi_out.shape} and residual {residual.shape}, "
                        f"expected {xi_star.shape} and ({xi_star.shape[0]},)")

    xi_star64 = xi_star.astype(np.float64)
    num_obstacles = int(np.sum(scene.mask))
    obstacle_free = num_obstacles == 0
    conflicts = start_conflicts(scene, config)
    rec: dict[str, Any] = {"batch": int(p.shape[0]), "obstacles": num_obstacles, "obstacle_free": obstacle_free,
                           "infeasible_start": conflicts or None, "jax_qp_time_s": jax_qp_time,
                           "jax_projection_time_s": proj_time, "samples": [], "failures": []}
    for j in range(p.shape[0]):
        finite = bool(np.all(np.isfinite(xi_out[j])) and np.isfinite(residual[j]))
        s: dict[str, Any] = {"index": j, "behaviour": [float(v) for v in p_np[j]],
                             "jax_residual": float(residual[j]), "jax_finite": finite}
        obj_jax = 0.5 * float(np.sum((xi_out[j] - xi_star64[j]) ** 2)) if finite else float("nan")
        s["jax_objective"] = obj_jax
        s["jax_violation"] = (projection_constraints(xi_out[j], scene, config).max_violation if finite
                              else float("nan"))
        jax_ok = finite and s["jax_residual"] <= tol.projection_residual
        s["jax_converged"] = jax_ok
        # ---- QP: independent definition, then the shared-matrix cross-check
        ind = solve_qp_independent(p_np[j], np.asarray(scene.ego))
        if ind.success:
            dist = _rel(xi_star64[j], ind.xi)
            gap = (qp_cost(xi_star64[j], p_np[j]) - ind.objective) / max(1.0, ind.objective)
            s["qp_independent"] = {"distance": dist, "objective_gap": gap, "time_s": ind.solve_time_s,
                                   "status": ind.status}
            bound = max(tol.qp_solution, TOL.QP_INDEPENDENT_AGREEMENT)
            if dist > bound:
                rec["failures"].append(f"QP vs its independent definition: sample {j} distance {dist:.2e} > {bound:.0e}")
        else:
            s["qp_independent"] = {"status": ind.status}
            rec["failures"].append(f"independent QP reference failed: {ind.status}")
        for name in ("OSQP", "CLARABEL"):
            ref = solve_qp_reference(p_np[j], np.asarray(scene.ego), name)
            key = name.lower()
            if not ref.success:
                s[f"qp_{key}"] = {"status": ref.status}
                rec["failures"].append(f"QP {name} failed: {ref.status}")
                continue
            dist = _rel(xi_star64[j], ref.xi)
            s[f"qp_{key}"] = {"distance": dist, "time_s": ref.solve_time_s, "status": ref.status}
            if dist > tol.qp_solution:
                rec["failures"].append(f"QP vs {name}: sample {j} distance {dist:.2e} > {tol.qp_solution:.0e}")
        if conflicts:  # nothing to compare the projection with: listed, not judged
            rec["samples"].append(s)
            continue
        # ---- obstacle-free: certified optimum, every sample
        if obstacle_free and config.v_min == 0:
            soc = solve_projection_socp(xi_star64[j], scene, config)
            if soc.success:
                gap = (obj_jax - soc.objective) / max(soc.objective, 1e-9)
                s["socp"] = {"distance": _rel(xi_out[j], soc.xi) if finite else float("nan"),
                             "objective_gap": gap, "objective": soc.objective, "time_s": soc.solve_time_s}
                if not (gap <= TOL.SOCP_OBJECTIVE_GAP and s["jax_violation"] <= TOL.PROJECTION_VIOLATION):
                    rec["failures"].append(f"obstacle-free sample {j}: objective gap {gap:.2e}, "
                                           f"violation {s['jax_violation']:.2e}")
            else:
                s["socp"] = {"status": soc.status}
                rec["failures"].append(f"Clarabel SOCP failed: {soc.status}")
        # ---- Ipopt cold (at xi*) and warm (at the answer); iteration cap and wall clock
        opts = {"max_iter": int(max_iter)}
        cold = solve_projection_ipopt(xi_star64[j], scene, config, max_wall_time_s=max_wall_time_s, options=opts)
        s["ipopt_cold"] = _ipopt_record(cold, ipopt_verdict(cold))
        s["ipopt_cold"]["distance"] = _rel(xi_out[j], cold.xi) if finite else float("nan")
        if finite:
            warm = solve_projection_ipopt(xi_star64[j], scene, config, xi0=xi_out[j],
                                          max_wall_time_s=max_wall_time_s, options=opts)
            s["ipopt_warm"] = _ipopt_record(warm, ipopt_verdict(warm))
            s["ipopt_warm"]["move"] = _rel(warm.xi, xi_out[j])
        else:
            s["ipopt_warm"] = {"success": False, "verdict": "not_run", "status": "answer not finite"}
        refs = [(r["objective"], name) for name, r in (("cold", s["ipopt_cold"]), ("warm", s["ipopt_warm"]))
                if r["success"]]
        if refs:
            ref_obj, source = min(refs)
            s["reference_objective"], s["reference_source"] = ref_obj, source
            s["objective_ratio"] = obj_jax / max(ref_obj, 1e-9)
            s["better"] = ("jax" if jax_ok and obj_jax < ref_obj - 1e-9 else
                           "ipopt" if not jax_ok or obj_jax > ref_obj + 1e-9 else "tie")
        if cold.success:
            s["objective_ratio_cold"] = obj_jax / max(cold.objective, 1e-9)
        if not obstacle_free:
            s["passes"] = bool(refs) and jax_ok and s["objective_ratio"] <= TOL.IPOPT_OBJECTIVE_RATIO
            s["passes_cold"] = cold.success and jax_ok and s["objective_ratio_cold"] <= TOL.IPOPT_OBJECTIVE_RATIO
        rec["samples"].append(s)
    return rec


def _fraction(num: int, den: int) -> float | None:
    return num / den if den else None


def summarise(records: dict[str, dict], skipped: list[tuple[str, str]] | None = None) -> dict[str, Any]:
    """Statistics and criteria over all samples of all compared scenes.

    ``criteria`` lists {"name", "held", "detail"}; ``failing`` maps scene names (or
    "(all scenes)") to messages; a run passes when ``failing`` is empty.
    """
    skipped = list(skipped or [])
    infeasible = {n: r["infeasible_start"] for n, r in records.items() if r["infeasible_start"]}
    judged = {n: r for n, r in records.items() if not r["infeasible_start"]}
    samples = [s for r in judged.values() for s in r["samples"]]
    every = [s for r in records.values() for s in r["samples"]]
    out: dict[str, Any] = {"scenes": len(records), "scenes_judged": len(judged), "samples": len(samples),
                           "skipped": [{"scene": n, "error": m} for n, m in skipped],
                           "infeasible_start": [{"scene": n, "conflicts": c} for n, c in infeasible.items()]}
    jax_qp = float(np.median([r["jax_qp_time_s"] for r in records.values()])) if records else None
    jax_pr = float(np.median([r["jax_projection_time_s"] for r in judged.values()])) if judged else None

    def ratio(t):
        return t["median"] / jax_pr if t.get("count") and jax_pr else None

    for key in ("qp_independent", "qp_osqp", "qp_clarabel"):
        rows = [s[key] for s in every if "distance" in s.get(key, {})]
        t = _stats([x["time_s"] for x in rows])
        out[key] = {"distance": _stats([x["distance"] for x in rows]), "time_s": t, "jax_time_s": jax_qp,
                    "throughput_ratio": t["median"] / jax_qp if t.get("count") and jax_qp else None}
    out["qp_independent"]["objective_gap"] = _stats([s["qp_independent"]["objective_gap"] for s in every
                                                     if "objective_gap" in s.get("qp_independent", {})])
    soc = [s for s in samples if "objective_gap" in s.get("socp", {})]
    t = _stats([s["socp"]["time_s"] for s in soc])
    out["socp"] = {"samples": len(soc), "distance": _stats([s["socp"]["distance"] for s in soc]),
                   "objective_gap": _stats([s["socp"]["objective_gap"] for s in soc]),
                   "jax_violation": _stats([s["jax_violation"] for s in soc]),
                   "time_s": t, "jax_time_s": jax_pr, "throughput_ratio": ratio(t)}
    obst = [s for r in judged.values() if not r["obstacle_free"] for s in r["samples"]]
    solved = [s for s in obst if "reference_objective" in s]
    solved_cold = [s for s in obst if s["ipopt_cold"]["success"]]
    converged = [s for s in samples if s["jax_converged"]]
    warm_judged = [s for s in converged if s["ipopt_warm"].get("success")]
    warm_ok = [s for s in warm_judged if s["ipopt_warm"]["move"] <= TOL.IPOPT_WARM_START_MOVE]
    t = _stats([s["ipopt_cold"]["time_s"] for s in samples])
    conv_solved = [s for s in solved if s["jax_converged"]]
    conv_cold = [s for s in solved_cold if s["jax_converged"]]
    out["ipopt"] = {
        "obstacle_samples": len(obst),
        "cold_verdicts": dict(Counter(s["ipopt_cold"]["verdict"] for s in samples)),
        "warm_verdicts": dict(Counter(s["ipopt_warm"]["verdict"] for s in samples)),
        "reference_solved": len(solved), "cold_solved": len(solved_cold),
        "reference_from_warm": sum(s["reference_source"] == "warm" for s in solved),
        "jax_converged": len(converged),
        "fraction_passing": _fraction(sum(s["passes"] for s in solved), len(solved)),
        "fraction_passing_cold": _fraction(sum(s["passes_cold"] for s in solved_cold), len(solved_cold)),
        "objective_ratio": _stats([s["objective_ratio"] for s in conv_solved]),
        "objective_ratio_cold": _stats([s["objective_ratio_cold"] for s in conv_cold]),
        "objective_gap_percent": _stats([100 * (s["objective_ratio"] - 1) for s in conv_solved]),
        "jax_better": sum(s.get("better") == "jax" for s in solved),
        "ipopt_better": sum(s.get("better") == "ipopt" for s in solved),
        "ipopt_cold_violation": _stats([s["ipopt_cold"]["violation"] for s in solved_cold]),
        "ipopt_iterations": _stats([s["ipopt_cold"]["iterations"] for s in samples]),
        "jax_violation": _stats([s["jax_violation"] for s in samples]),
        "warm_move": _stats([s["ipopt_warm"]["move"] for s in warm_judged]),
        "warm_move_fraction": _fraction(len(warm_ok), len(warm_judged)),
        "time_s": t, "jax_time_s": jax_pr, "throughput_ratio": ratio(t),
    }
    failing: dict[str, list[str]] = {n: list(r["failures"]) for n, r in records.items() if r["failures"]}
    criteria = []
    ip = out["ipopt"]
    if obst:
        if not solved:
            verdicts = ", ".join(f"{k} {v}" for k, v in sorted(ip["cold_verdicts"].items()))
            criteria.append({"name": "ipopt", "held": False,
                             "detail": f"Ipopt solved none of the {len(obst)} obstacle samples (cold: {verdicts})"})
        else:
            frac = ip["fraction_passing"]
            criteria.append({"name": "headline", "held": frac >= TOL.IPOPT_PASS_FRACTION,
                             "detail": f"{100 * frac:.1f} % of {len(solved)} Ipopt-solved obstacle samples converged "
                                       f"and within {TOL.IPOPT_OBJECTIVE_RATIO:g} x the multi-start reference "
                                       f"(needs {100 * TOL.IPOPT_PASS_FRACTION:.0f} %)"})
    if warm_judged:
        frac = ip["warm_move_fraction"]
        criteria.append({"name": "warm_start", "held": frac >= TOL.IPOPT_WARM_START_FRACTION,
                         "detail": f"Ipopt moved {100 * frac:.1f} % of {len(warm_judged)} converged answers by <= "
                                   f"{TOL.IPOPT_WARM_START_MOVE:g} (needs {100 * TOL.IPOPT_WARM_START_FRACTION:.0f} %)"})
    for c in criteria:
        if not c["held"]:
            failing.setdefault("(all scenes)", []).append(c["detail"])
    out["criteria"] = criteria
    out["failing"] = failing
    return out


def _print_summary(summary: dict[str, Any], solver_label: str) -> None:
    def row(name, stats, unit=""):
        if not stats.get("count"):
            return f"  {name:30s} (none)"
        return (f"  {name:30s} median {stats['median']:10.3e}  p95 {stats['p95']:10.3e}  "
                f"max {stats['max']:10.3e} {unit}")

    def throughput(s, what):
        if s["throughput_ratio"] is not None:
            print(f"  JAX batched time per {what} {s['jax_time_s']:.3e} s -> throughput ratio "
                  f"{s['throughput_ratio']:.0f}x")

    def pct(x):
        return "n/a" if x is None else f"{100 * x:.1f} %"

    print(f"solver: {solver_label}; scenes compared: {summary['scenes_judged']}, samples: {summary['samples']}; "
          f"infeasible at t = 0: {len(summary['infeasible_start'])}; skipped: {len(summary['skipped'])}")
    for key, title in (("qp_independent", "QP: JAX vs its independent definition (Clarabel)"),
                       ("qp_osqp", "QP: JAX vs OSQP (same matrices)"),
                       ("qp_clarabel", "QP: JAX vs Clarabel (same matrices)")):
        s = summary[key]
        print(title)
        print(row("solution distance (rel)", s["distance"]))
        if "objective_gap" in s:
            print(row("objective gap (rel)", s["objective_gap"]))
        print(row("reference time per QP", s["time_s"], "s"))
        throughput(s, "QP")
    s = summary["socp"]
    print(f"Obstacle-free projection: {solver_label} vs Clarabel SOCP (global optimum), {s['samples']} samples")
    for label, key in (("solution distance (rel)", "distance"), ("objective gap (rel)", "objective_gap"),
                       ("constraint violation", "jax_violation")):
        print(row(label, s[key]))
    print(row("reference time per problem", s["time_s"], "s"))
    throughput(s, "projection")
    s = summary["ipopt"]
    print(f"Projection with obstacles: {solver_label} vs Ipopt ({s['obstacle_samples']} obstacle samples)")
    print(f"  Ipopt cold verdicts: {s['cold_verdicts']}; warm verdicts: {s['warm_verdicts']}")
    print(f"  multi-start reference (best of cold at xi* and warm at the answer) on {s['reference_solved']} "
          f"obstacle samples ({s['reference_from_warm']} from the warm start); cold alone on {s['cold_solved']}")
    print(f"  converged (c_res <= tol) on {s['jax_converged']} of {summary['samples']}")
    print(row("objective ratio (converged)", s["objective_ratio"]))
    print(row("objective ratio, cold only", s["objective_ratio_cold"]))
    print(f"  converged and within {TOL.IPOPT_OBJECTIVE_RATIO:g} x the multi-start reference: "
          f"{pct(s['fraction_passing'])} (cold only: {pct(s['fraction_passing_cold'])}); "
          f"solver better on {s['jax_better']}, Ipopt better on {s['ipopt_better']}")
    print(row("constraint violation", s["jax_violation"]))
    print(row("Ipopt constraint violation", s["ipopt_cold_violation"]))
    print(row("Ipopt iterations (cold)", s["ipopt_iterations"]))
    print(row("Ipopt warm-start move (rel)", s["warm_move"]))
    print(f"  warm-start move <= {TOL.IPOPT_WARM_START_MOVE:g}: {pct(s['warm_move_fraction'])} of converged answers")
    print(row("Ipopt time per problem", s["time_s"], "s"))
    if s["throughput_ratio"] is not None:
        print(f"  throughput ratio (Ipopt one at a time / solver batched): {s['throughput_ratio']:.0f}x")
    for item in summary["infeasible_start"]:
        print(f"infeasible at t = 0 (not judged): {item['scene']}: "
              + "; ".join(c["message"] for c in item["conflicts"]))


# ------------------------------------------------------------------------------------ CLI
from diffproj.argtypes import batch_int, int_at_least, iterations_int  # noqa: E402

from .solvers import PluginError  # noqa: E402


def _guard_plugin(label: str, solver: Callable) -> Callable:
    """``solver`` with ``SystemExit`` turned into ``PluginError`` naming the plug-in: a
    plug-in must return, never end the comparison."""
    def guarded(*args, **kwargs):
        try:
            return solver(*args, **kwargs)
        except SystemExit as exc:
            raise PluginError(f"solver plug-in {label!r} called sys.exit({exc.code!r}) instead of returning "
                              "(xi, residual): a bug in the plug-in") from None

    return guarded


class _Parser(argparse.ArgumentParser):
    """argparse with a single-line error and exit status 2."""

    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}\n")


def _positive_seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds, got {text!r}") from None
    if not (value > 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"expected a finite number of seconds > 0, got {text}")
    return value


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="python -m reference.compare", description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", help=f"scene file ({SCENE_DOC}); default: the built-in suite")
    ap.add_argument("--json", help="append one JSON Lines record per scene to this file, and write the "
                                   "summary to FILE.summary.json at the end")
    ap.add_argument("--solver", default="diffproj-polish",
                    help="solver under test: diffproj-polish (default: ADMM then polish), diffproj (ADMM only), "
                         "diffproj-solve, paper, or module:function (docs/solver-plugins.md)")
    ap.add_argument("--iterations", type=iterations_int, default=1000,
                    help="projection iterations, >= 1 (default 1000: the obstacle-free tolerance needs them)")
    ap.add_argument("--dtype", choices=("float32", "float64"), default="float64")
    ap.add_argument("--samples", type=batch_int, default=4,
                    help="behavioural inputs per scene, >= 1 and within the memory cap (built-in suite, or "
                         "scenes that give none)")
    ap.add_argument("--max-wall-time", type=_positive_seconds, default=TOL.IPOPT_MAX_WALL_TIME_S,
                    help=f"Ipopt wall-clock limit per solve in s, > 0 (default {TOL.IPOPT_MAX_WALL_TIME_S:g})")
    ap.add_argument("--ipopt-max-iter", type=int_at_least(1), default=TOL.IPOPT_MAX_ITER,
                    help=f"Ipopt iteration limit per solve, >= 1 (default {TOL.IPOPT_MAX_ITER})")
    ap.add_argument("--limit", type=int_at_least(1), default=None, help="only the first N scenes")
    ap.add_argument("--seed", type=int_at_least(0), default=0)
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    return ap


def _run(args: argparse.Namespace) -> int:
    from diffproj.io import JsonlWriter, OutputPathError
    from diffproj.scene import SceneError
    from diffproj.scene_json import load_scenes

    from .solvers import resolve_solver
    from .suite import builtin_suite

    def bad(message: str) -> int:
        print(f"error: {message}", file=sys.stderr)
        return 2

    from diffproj.argtypes import memory_problem

    problem = memory_problem(args.samples, args.dtype, what=f"--samples {args.samples}",
                             iterations=args.iterations, history=True)
    if problem:
        return bad(problem)
    label, solver = resolve_solver(args.solver)  # SolverSpecError: exit 2, PluginError: exit 3 (main)
    solver = _guard_plugin(label, solver)
    source = args.scenes or "built-in suite"
    skipped: list[tuple[str, str]] = []
    if args.scenes:
        try:
            loaded = load_scenes(args.scenes, strict=False)
        except SceneError as exc:
            return bad(f"{exc} (format: {SCENE_DOC})")
        specs, skipped = loaded.specs, list(loaded.errors)
    else:
        specs = builtin_suite(samples_per_scene=args.samples)
    if args.limit is not None:
        specs = specs[: args.limit]
    for name, msg in skipped:
        print(f"error: {source}: skipped scene {name}: {msg} (format: {SCENE_DOC})", file=sys.stderr)
    if not specs:
        return bad(f"{source}: nothing to compare ({len(skipped)} scene(s) skipped, none usable)")
    for spec in specs:
        if spec.behaviour is not None:
            problem = memory_problem(spec.behaviour.shape[0], args.dtype, iterations=args.iterations, history=True,
                                     what=f"{source}: scene {spec.name!r}: field 'behaviour' has "
                                          f"{spec.behaviour.shape[0]} entries")
            if problem:
                return bad(problem)
    writer = None
    if args.json:
        try:
            writer = JsonlWriter(args.json)
        except OutputPathError as exc:
            return bad(str(exc))

    import jax

    jax.config.update("jax_enable_x64", True)
    from tqdm import tqdm

    records: dict[str, dict] = {}
    try:
        if writer:
            for name, msg in skipped:
                writer.append({"scene": name, "status": "skipped", "error": msg})
        for spec in tqdm(specs, desc="compare", unit="scene", file=sys.stderr, disable=args.quiet):
            try:
                rec = compare_scene(spec, iterations=args.iterations, dtype=args.dtype, samples=args.samples,
                                    seed=args.seed, max_wall_time_s=args.max_wall_time,
                                    max_iter=args.ipopt_max_iter, solver=solver)
            except SceneError as exc:  # only scene validation makes a scene "skipped"
                skipped.append((spec.name, str(exc)))
                print(f"error: {source}: skipped scene {spec.name!r}: {exc}", file=sys.stderr)
                if writer:
                    writer.append({"scene": spec.name, "status": "skipped", "error": str(exc)})
                continue
            records[spec.name] = rec
            if writer:
                status = "infeasible_start" if rec["infeasible_start"] else ("failed" if rec["failures"] else "ok")
                writer.append({"scene": spec.name, "status": status} | rec)
        summary = summarise(records, skipped)
        nothing = summary["scenes_judged"] == 0
        summary.update(solver=label, iterations=args.iterations, dtype=args.dtype,
                       ipopt_max_iter=args.ipopt_max_iter, ipopt_max_wall_time_s=args.max_wall_time,
                       exit_status=1 if summary["failing"] else 2 if (skipped or nothing) else 0)
        if writer:
            writer.finish(summary)
    finally:
        if writer:
            writer.close()
    _print_summary(summary, label)
    if skipped:
        print(f"{len(skipped)} scene(s) skipped: " + ", ".join(n for n, _ in skipped))
    failing = summary["failing"]
    if failing:
        print("FAILED criteria in: " + ", ".join(failing))
        for name, msgs in failing.items():
            for m in msgs[:3]:
                print(f"  {name}: {m}")
        return 1
    if nothing:
        return bad(f"{source}: nothing compared: every scene was skipped or infeasible at t = 0")
    if skipped:
        print(f"criteria met on the scenes compared, but {len(skipped)} scene(s) were skipped (exit 2)")
        return 2
    print("all criteria met")
    return 0


def main(argv=None) -> int:
    from diffproj.io import ResultsWriteError

    from .solvers import SolverSpecError

    args = build_parser().parse_args(argv)
    try:
        return _run(args)
    except KeyboardInterrupt:
        raise
    except SolverSpecError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except (PluginError, ResultsWriteError) as exc:
        print(f"error: {exc} (exit 3)", file=sys.stderr)
        return 3
    except Exception:  # a bug, not bad input: show where
        traceback.print_exc()
        print("internal error (exit 3): please report it with the traceback above", file=sys.stderr)
        return 3


if __name__ == "__main__":
    sys.exit(main())
