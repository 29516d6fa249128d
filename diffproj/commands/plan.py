"""``diffproj plan``: plan on scenes of the shared JSON format (docs/scene-format.md) and
print, per scene, the chosen sample's residuals; ``--json`` appends one record per scene."""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

from ..argtypes import MEMORY_CAP_BYTES, memory_problem, projection_memory_bytes
from ._common import guarded, set_dtype


#: refuse a run whose projection state would need more than this (bytes, estimated; the
#: derivation is in diffproj/argtypes.py)
PLAN_MEMORY_CAP_BYTES = MEMORY_CAP_BYTES
SCENE_DOC = "docs/scene-format.md"


def plan_memory_bytes(batch: int, dtype: str, max_obstacles: int = 10, num_samples: int = 100, *,
                      iterations: int = 0, history: bool = False) -> int:
    """Estimated peak bytes of the projection state for ``batch`` inputs (see the cap)."""
    return projection_memory_bytes(batch, dtype, iterations=iterations, history=history,
                                   max_obstacles=max_obstacles, num_samples=num_samples)


class PlanInputError(Exception):
    """Bad input to ``plan``: one line on stderr, exit 2."""


def _plan(args: argparse.Namespace) -> int:
    """Exit 0: every scene planned with finite results (infeasible-start scenes included
    unless --strict); 1: a non-finite result, or --strict and an infeasible start; 2: bad
    input (one line each) or nothing to plan; 3: a bug (traceback), or the results could
    not be written (one line; the previous results are kept)."""
    from ..config import AdmmConfig, PlannerConfig, ProjectionConfig
    from ..io import JsonlWriter, OutputPathError
    from ..scene import SceneError
    from ..scene_json import builtin_scenes, load_scenes

    proj = ProjectionConfig(admm=AdmmConfig(iterations=args.iterations)) if args.iterations is not None else ProjectionConfig()
    cfg = PlannerConfig(projection=proj)
    kwargs = dict(max_obstacles=proj.problem.max_obstacles, num_segments=cfg.behaviour.num_segments,
                  default_v_des=cfg.selection.v_des)
    source = args.scenes or "built-in scenes"
    skipped: list[tuple[str, str]] = []
    try:
        if args.scenes:
            loaded = load_scenes(args.scenes, strict=False, **kwargs)
            specs, skipped = loaded.specs, list(loaded.errors)
        else:
            specs = builtin_scenes(**kwargs)
    except SceneError as exc:
        raise PlanInputError(f"{exc} (format: {SCENE_DOC})") from None
    for label, msg in skipped:
        print(f"error: {source}: skipped scene {label}: {msg} (format: {SCENE_DOC})", file=sys.stderr)
    if not specs:
        raise PlanInputError(f"{source}: nothing to plan ({len(skipped)} scene(s) skipped, none usable)")
    num_samples = cfg.basis.num_samples
    for spec in specs:
        batch = spec.behaviour.shape[0] if spec.behaviour is not None else args.batch
        what = (f"scene {spec.name!r}: field 'behaviour' has {batch} entries" if spec.behaviour is not None
                else f"--batch {batch}")
        problem = memory_problem(batch, args.dtype, what=what, iterations=proj.admm.iterations, history=proj.execution.history,
                                 max_obstacles=proj.problem.max_obstacles, num_samples=num_samples)
        if problem:
            raise PlanInputError(f"{source}: {problem}")
    writer = None
    if args.json:
        try:
            writer = JsonlWriter(args.json)
        except OutputPathError as exc:
            raise PlanInputError(str(exc)) from None
    try:
        return _plan_scenes(args, cfg, specs, skipped, source, writer)
    finally:
        if writer:
            writer.close()


def _polish_choice(planner, scene, out, idx: int, dtype) -> dict[str, Any]:
    """``projection.polish.polish`` of the chosen sample: its residual, objective and
    coefficients, for ``diffproj plan --polish``."""
    import jax.numpy as jnp
    import numpy as np

    xi_star = jnp.asarray(np.asarray(out.xi_star)[idx], dtype)
    xi = jnp.asarray(np.asarray(out.xi)[idx], dtype)
    from ..projection.polish import polish
    from ..tolerances import tolerances_for

    res = polish(planner.solver, xi_star, scene.astype(dtype), xi)
    before = 0.5 * float(np.sum((np.asarray(xi, np.float64) - np.asarray(xi_star, np.float64)) ** 2))
    feasible = float(res.residual.total) <= tolerances_for(dtype).projection_residual
    return {"refined": bool(res.polished), "feasible": feasible, "objective": float(res.objective),
            "objective_before": before,
            "residual": {k: float(v) for k, v in res.residual._asdict().items()} | {"total": float(res.residual.total)},
            "xi": [float(v) for v in np.asarray(res.xi)], "convex_steps": int(res.steps)}


def _plan_scenes(args, cfg, specs, skipped, source, writer) -> int:
    set_dtype(args.dtype)
    import jax
    import numpy as np
    from tqdm import tqdm

    from ..feasibility import start_conflicts
    from ..planner import Planner, positions
    from ..scene import SceneError

    planner = Planner(cfg)
    dtype = np.dtype(args.dtype)
    counts = {"ok": 0, "infeasible_start": 0, "non_finite": 0}
    names: dict[str, list[str]] = {k: [] for k in counts}
    if writer:
        for label, msg in skipped:
            writer.append({"scene": label, "status": "skipped", "error": msg})
    header = (f"{'scene':28s} {'B':>5s} {'pick':>5s} {'obstacle':>9s} {'velocity':>9s} {'accel':>9s} "
              f"{'lane':>9s} {'c_res med':>9s} {'c_res p90':>9s} {'solve ms':>9s}  status")
    print(header)
    for spec in tqdm(specs, desc="plan", unit="scene", file=sys.stderr, disable=args.quiet):
        behaviours = spec.behaviour if spec.behaviour is not None else plan_grid(spec.scene, args.batch)
        behaviours = np.asarray(behaviours, dtype=dtype)
        conflicts = start_conflicts(spec.scene, cfg.projection)
        try:
            t0 = time.perf_counter()
            out = planner.plan(spec.scene, behaviours, name=spec.name, require_feasible=False)
            jax.block_until_ready(out)
            first = time.perf_counter() - t0
            t0 = time.perf_counter()
            out = planner.plan(spec.scene, behaviours, name=spec.name, require_feasible=False)
            jax.block_until_ready(out)
            solve = time.perf_counter() - t0
            finite_xi = True
        except SceneError as exc:  # validation only; anything else is a bug (exit 3)
            skipped.append((spec.name, str(exc)))
            print(f"error: {source}: skipped scene {spec.name!r}: {exc}", file=sys.stderr)
            if writer:
                writer.append({"scene": spec.name, "status": "skipped", "error": str(exc)})
            continue
        except FloatingPointError:  # the planner's guard: non-finite xi
            finite_xi, out, first, solve = False, None, 0.0, 0.0
        record: dict[str, Any] = {"scene": spec.name, "batch": int(behaviours.shape[0]),
                                  "iterations": cfg.projection.admm.iterations, "dtype": args.dtype}
        if out is not None:
            idx = int(out.selection.index)
            res = out.residual
            chosen = {k: float(np.asarray(v)[idx]) for k, v in res._asdict().items()}
            total = np.asarray(res.total)
            finite = finite_xi and bool(np.all(np.isfinite(total))) and all(
                bool(np.all(np.isfinite(np.asarray(v)))) for v in res)
        else:
            finite = False
        if not finite:
            status = "non_finite"
        elif conflicts:
            status = "infeasible_start"
        else:
            status = "ok"
        counts[status] += 1
        names[status].append(spec.name)
        record["status"] = status
        record["infeasible_start"] = conflicts or None
        if out is not None:
            xy = np.asarray(positions(out.chosen, cfg.basis))
            record.update({
                "chosen_index": idx,
                "chosen_behaviour": [float(v) for v in behaviours[idx]],
                "chosen_residual": chosen | {"total": float(total[idx])},
                "residual_batch": {"median": float(np.median(total)), "p90": float(np.percentile(total, 90)),
                                   "min": float(np.min(total)), "max": float(np.max(total))},
                "solve_time_s": solve,
                "compile_time_s": max(first - solve, 0.0),
                "trajectory": {"t": [float(v) for v in np.asarray(planner.solver.matrices.t)],
                               "x": [float(v) for v in xy[:, 0]], "y": [float(v) for v in xy[:, 1]]},
            })
            if args.polish:
                record["polished"] = _polish_choice(planner, spec.scene, out, idx, dtype)
            print(f"{spec.name:28s} {record['batch']:5d} {idx:5d} {chosen['obstacle']:9.2e} "
                  f"{chosen['velocity']:9.2e} {chosen['acceleration']:9.2e} {chosen['lane']:9.2e} "
                  f"{record['residual_batch']['median']:9.2e} {record['residual_batch']['p90']:9.2e} "
                  f"{1000 * solve:9.1f}  {status}")
        else:
            print(f"{spec.name:28s} {record['batch']:5d} {'-':>5s} {'':57s}  {status}")
        if out is not None and args.polish:
            pol = record["polished"]
            verdict = ("kept (no better point found)" if not pol["refined"] else
                       "a KKT point" if pol["feasible"] else "less violating, still infeasible")
            print(f"  {spec.name}: polished choice: c_res {pol['residual']['total']:.2e}, objective "
                  f"{pol['objective']:.4g} (was {pol['objective_before']:.4g}): {verdict}")
        if status == "infeasible_start":
            print(f"  {spec.name}: infeasible at t = 0 (least-violating plan returned): "
                  + "; ".join(c["message"] for c in conflicts))
        if writer:
            writer.append(record)
    failed = counts["non_finite"] + (counts["infeasible_start"] if args.strict else 0)
    rc = 1 if failed else (2 if skipped else 0)
    summary = {"scenes": len(specs), "planned": counts["ok"] + counts["infeasible_start"], "counts": counts,
               "names": names, "skipped": [{"scene": n, "error": m} for n, m in skipped],
               "strict": bool(args.strict), "exit_status": rc}
    if writer:
        writer.finish(summary)
    parts = [f"{counts['ok']} ok", f"{counts['infeasible_start']} infeasible at t = 0",
             f"{counts['non_finite']} non-finite", f"{len(skipped)} skipped"]
    print("plan: " + ", ".join(parts) + (f" ({', '.join(n for n, _ in skipped)})" if skipped else ""),
          file=sys.stderr)
    if counts["non_finite"]:
        print("FAILED: non-finite results in " + ", ".join(names["non_finite"]), file=sys.stderr)
    if args.strict and counts["infeasible_start"]:
        print("FAILED (--strict): infeasible at t = 0: " + ", ".join(names["infeasible_start"]), file=sys.stderr)
    return rc


def plan_grid(scene, batch: int):
    """Exactly ``batch`` behavioural inputs for ``plan``: ``default_grid``'s speed x offset
    grid when it has that many, else ``batch`` inputs spread evenly over the smallest such
    grid that has more (``default_grid`` rounds to whole speeds x offsets: 16 gives 3 x 5)."""
    import numpy as np

    from ..behaviour import default_grid

    size = int(batch)
    grid = default_grid(scene, size)
    while grid.shape[0] < batch:
        size += 1
        grid = default_grid(scene, size)
    if grid.shape[0] == batch:
        return grid
    return grid[np.round(np.linspace(0, grid.shape[0] - 1, batch)).astype(int)]


plan_command = guarded(_plan, (PlanInputError,))
