"""Command line: ``diffproj plan | bench | report | render | collect | train``.

``plan`` reads scenes in the shared JSON format; ``bench`` drives highway-env episodes and
appends one record per episode; ``report`` plots a bench directory; ``render`` films one
episode. Results are written incrementally and atomically, so an interrupted run keeps what
it had.
"""

from __future__ import annotations

import argparse
import sys
import time
import types
from typing import Any, Sequence

from ._xla import configure_cpu
from .argtypes import (MEMORY_CAP_BYTES, batch_int, episodes_int, iterations_int, memory_problem,
                       positive_int as _positive_int, projection_memory_bytes, retries_int, seed_problem, steps_int)


def _set_dtype(name: str) -> None:
    import jax

    jax.config.update("jax_enable_x64", name == "float64")


#: refuse a run whose projection state would need more than this (bytes, estimated; the
#: derivation is in diffproj/argtypes.py)
PLAN_MEMORY_CAP_BYTES = MEMORY_CAP_BYTES
SCENE_DOC = "docs/scene-format.md"


def plan_memory_bytes(batch: int, dtype: str, max_obstacles: int = 10, num_samples: int = 100, *,
                      iterations: int = 0, history: bool = False) -> int:
    """Estimated peak bytes of the projection state for ``batch`` inputs (see the cap)."""
    return projection_memory_bytes(batch, dtype, iterations=iterations, history=history,
                                   max_obstacles=max_obstacles, num_samples=num_samples)


class _PlanInputError(Exception):
    """Bad input to ``plan``: one line on stderr, exit 2."""


def _plan_command(args: argparse.Namespace) -> int:
    """Exit 0: every scene planned with finite results (infeasible-start scenes included
    unless --strict); 1: a non-finite result, or --strict and an infeasible start; 2: bad
    input (one line each) or nothing to plan; 3: a bug (traceback), or the results could
    not be written (one line; the previous results are kept)."""
    try:
        return _plan(args)
    except _PlanInputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        raise
    except Exception as exc:
        return _unexpected(exc)


def _unexpected(exc: Exception) -> int:
    """Exit 3: a results file that could not be written is one line; anything else is a bug
    and gets its traceback."""
    from .io import ResultsWriteError
    from .jobs import TaskLostError

    if isinstance(exc, (ResultsWriteError, TaskLostError)):
        print(f"error: {exc} (exit 3)", file=sys.stderr)
        return 3
    import traceback

    traceback.print_exception(exc)
    print("internal error (exit 3): please report it with the traceback above", file=sys.stderr)
    return 3


def _guarded(command):
    """A subcommand with the documented exit codes: what it returns (0, 1, 2), 2 for a run
    directory held by another run (one line), 3 for a results write that failed or a bug."""
    def run(args: argparse.Namespace) -> int:
        from .io import RunLockedError

        try:
            return command(args)
        except RunLockedError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        except KeyboardInterrupt:
            raise
        except Exception as exc:
            return _unexpected(exc)

    run.__name__ = run.__qualname__ = command.__name__
    run.__doc__ = command.__doc__
    return run


def _plan(args: argparse.Namespace) -> int:
    from .config import PlannerConfig, ProjectionConfig
    from .io import JsonlWriter, OutputPathError
    from .scene import SceneError
    from .scene_json import builtin_scenes, load_scenes

    proj = ProjectionConfig(iterations=args.iterations) if args.iterations is not None else ProjectionConfig()
    cfg = PlannerConfig(projection=proj)
    kwargs = dict(max_obstacles=proj.max_obstacles, num_segments=cfg.behaviour.num_segments,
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
        raise _PlanInputError(f"{exc} (format: {SCENE_DOC})") from None
    for label, msg in skipped:
        print(f"error: {source}: skipped scene {label}: {msg} (format: {SCENE_DOC})", file=sys.stderr)
    if not specs:
        raise _PlanInputError(f"{source}: nothing to plan ({len(skipped)} scene(s) skipped, none usable)")
    num_samples = cfg.basis.num_samples
    for spec in specs:
        batch = spec.behaviour.shape[0] if spec.behaviour is not None else args.batch
        what = (f"scene {spec.name!r}: field 'behaviour' has {batch} entries" if spec.behaviour is not None
                else f"--batch {batch}")
        problem = memory_problem(batch, args.dtype, what=what, iterations=proj.iterations, history=proj.history,
                                 max_obstacles=proj.max_obstacles, num_samples=num_samples)
        if problem:
            raise _PlanInputError(f"{source}: {problem}")
    writer = None
    if args.json:
        try:
            writer = JsonlWriter(args.json)
        except OutputPathError as exc:
            raise _PlanInputError(str(exc)) from None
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
    from .projection.polish import polish
    from .tolerances import tolerances_for

    res = polish(planner.solver, xi_star, scene.astype(dtype), xi)
    before = 0.5 * float(np.sum((np.asarray(xi, np.float64) - np.asarray(xi_star, np.float64)) ** 2))
    feasible = float(res.residual.total) <= tolerances_for(dtype).projection_residual
    return {"refined": bool(res.polished), "feasible": feasible, "objective": float(res.objective),
            "objective_before": before,
            "residual": {k: float(v) for k, v in res.residual._asdict().items()} | {"total": float(res.residual.total)},
            "xi": [float(v) for v in np.asarray(res.xi)], "convex_steps": int(res.steps)}


def _plan_scenes(args, cfg, specs, skipped, source, writer) -> int:
    _set_dtype(args.dtype)
    import jax
    import numpy as np
    from tqdm import tqdm

    from .feasibility import start_conflicts
    from .planner import Planner, positions
    from .scene import SceneError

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
                                  "iterations": cfg.projection.iterations, "dtype": args.dtype}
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

    from .behaviour import default_grid

    size = int(batch)
    grid = default_grid(scene, size)
    while grid.shape[0] < batch:
        size += 1
        grid = default_grid(scene, size)
    if grid.shape[0] == batch:
        return grid
    return grid[np.round(np.linspace(0, grid.shape[0] - 1, batch)).astype(int)]


def _planner_names() -> tuple[str, ...]:
    from .planners import PLANNER_NAMES

    return PLANNER_NAMES


def _settings(args: argparse.Namespace):
    from .sim.config import get_preset
    from .sim.settings import BenchSettings

    return BenchSettings(preset=get_preset(args.preset), traffic=args.traffic, batch=args.batch,
                         iterations=args.iterations, duration=args.duration, dtype=args.dtype,
                         step=args.step, sim_changes=tuple(args.sim))


def _size_problem(args: argparse.Namespace, settings, episodes: int | None = None) -> str | None:
    """One line when the planning batch does not fit the memory cap or the seeds run past
    2^32 - 1 (diffproj/argtypes.py), else None."""
    batch = settings.planner_batch
    problem = memory_problem(batch, settings.dtype, what=f"--batch {batch}")
    return problem or (seed_problem(args.seed, episodes) if episodes is not None else None)


def _bench_command(args: argparse.Namespace) -> int:
    _set_dtype(args.dtype)
    from .bench.records import RecordFileError
    from .bench.runner import jobs_for, run_bench
    from .bench.summary import format_table, summarise
    from .jobs import RayUnavailableError

    settings = _settings(args)
    episodes = args.episodes or settings.preset.episodes
    problem = _size_problem(args, settings, episodes)
    if problem:
        print(f"error: {problem}", file=sys.stderr)
        return 2
    jobs = jobs_for(args.planner, args.lanes, args.density, episodes, args.seed)
    try:
        records = run_bench(jobs, settings, args.out, progress=not args.quiet, ray_address=args.ray,
                            max_retries=args.max_retries)
    except (ValueError, RecordFileError, RayUnavailableError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(format_table(summarise(records)))
    print(f"records: {args.out}/episodes.jsonl; summary: {args.out}/summary.json, summary.csv")
    return 0


def _report_command(args: argparse.Namespace) -> int:
    from .bench.records import RecordFileError
    from .bench.report import compare_runs, make_report

    try:
        if args.collisions:
            from .bench.forensic_report import collision_report
            from .bench.report import load_records, records_dir

            if args.other is not None:
                raise ValueError("--collisions takes one directory")
            paths, text = collision_report(load_records(args.directory), args.out or records_dir(args.directory))
            print(text)
        elif args.other is not None:
            paths, text = compare_runs(args.directory, args.other, out=args.out)
            print(text)
        else:
            paths = make_report(args.directory, out=args.out)
    except (ValueError, FileNotFoundError, RecordFileError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for path in paths:
        print(path)
    return 0


def _render_command(args: argparse.Namespace) -> int:
    _set_dtype(args.dtype)
    from .bench.render import render_episode
    from .bench.runner import build_planner

    settings = _settings(args)
    problem = _size_problem(args, settings)
    if problem:
        print(f"error: {problem}", file=sys.stderr)
        return 2
    try:
        planner = build_planner(args.planner, settings, args.lanes, args.density)
        result = render_episode(planner, settings.sim(args.lanes, args.density), args.seed, args.out)
    except (ValueError, RuntimeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"{result['path']}: {result['frames']} frames, collided={result['collided']}, "
          f"mean speed {result['mean_speed']:.2f} m/s")
    return 0


def _collect_command(args: argparse.Namespace) -> int:
    _set_dtype(args.dtype)
    from .jobs import RayUnavailableError
    from .learn.collect import collect
    from .learn.data import DatasetError
    from .planners.cem import CEMConfig

    settings = _settings(args)
    problem = _size_problem(args, settings, args.episodes)
    if problem:
        print(f"error: {problem}", file=sys.stderr)
        return 2
    try:
        entries = collect(args.out, settings, lanes=args.lanes, densities=args.density,
                          episodes=args.episodes, seed=args.seed, cem=CEMConfig(rounds=args.rounds),
                          progress=not args.quiet, ray_address=args.ray, max_retries=args.max_retries)
    except (DatasetError, RayUnavailableError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    from .learn.data import read_manifest

    shards = read_manifest(args.out)["shards"]
    print(f"{args.out}: {len(shards)} shards, {sum(s['rows'] for s in shards)} rows "
          f"({len(entries)} episodes collected now)")
    return 0


def _train_command(args: argparse.Namespace) -> int:
    from .learn.data import DatasetError
    from .learn.train import TRAIN_PRESETS, export_weights, train
    from .sim.config import get_preset
    from .sim.settings import BenchSettings, planner_config

    cfg = TRAIN_PRESETS[args.preset].replace(kind=args.model, projection=not args.no_projection, seed=args.seed)
    changes = {k: v for k, v in (("steps", args.steps), ("unroll", args.unroll), ("batch_size", args.batch_size),
                                 ("learning_rate", args.learning_rate), ("gradient", args.gradient),
                                 ("lane_weight", args.lane_weight))
               if v is not None}
    try:
        cfg = cfg.replace(**changes)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    pconf = planner_config(BenchSettings(preset=get_preset(args.sim_preset)), args.lanes, args.density)
    try:
        result = train(args.data, args.out, cfg, pconf, progress=not args.quiet)
    except (DatasetError, ValueError, FloatingPointError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    name = f"{args.model}{'' if cfg.projection else '-noproj'}"
    command = "diffproj train " + " ".join(sys.argv[2:]) if len(sys.argv) > 2 else "diffproj train"
    path = export_weights(args.out, name, result, cfg, {"data": str(args.data), "command": command})
    last = result["history"][-1]
    best = result.get("best")
    print(f"{path}: {result['steps']} steps, final loss {last['loss']:.4g}"
          + (f", validation loss {last['val_loss']:.4g}" if "val_loss" in last else "")
          + (f"; exported the step-{best['step']} model (lowest validation loss, {best['val_loss']:.4g})"
             if best else ""))
    return 0


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not value > 0 or value != value or value == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text}")
    return value


def _sim_change(text: str) -> tuple[str, Any]:
    """FIELD=VALUE for a SimConfig field, VALUE read as the field's type."""
    import dataclasses

    from .sim.config import SimConfig

    key, sep, raw = text.partition("=")
    fields = {f.name: f for f in dataclasses.fields(SimConfig)}
    if not sep or key not in fields or key in ("lanes", "vehicles_density", "traffic", "duration"):
        settable = sorted(k for k in fields if k not in ("lanes", "vehicles_density", "traffic", "duration"))
        raise argparse.ArgumentTypeError(f"expected FIELD=VALUE with FIELD one of {settable}, got {text!r}")
    kind = type(fields[key].default)
    try:
        if kind is bool:
            if raw.lower() not in ("true", "false", "1", "0"):
                raise ValueError(raw)
            value: Any = raw.lower() in ("true", "1")
        else:
            value = kind(raw)
        SimConfig().replace(**{key: value})
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"--sim {text}: {exc}") from None
    return key, value


def _add_driving_options(p: argparse.ArgumentParser, *, multiple: bool, planner: bool = True) -> None:
    nargs = "+" if multiple else None
    if planner:
        p.add_argument("--planner", nargs=nargs, choices=_planner_names(), required=True,
                       help="planner(s): " + ", ".join(_planner_names()))
    p.add_argument("--lanes", nargs=nargs, type=int, choices=(2, 4), default=[4] if multiple else 4,
                   help="road type(s): 2 or 4 lanes (default 4)")
    p.add_argument("--density", nargs=nargs, type=_positive_float, default=[1.5] if multiple else 1.5,
                   help="highway-env vehicles_density value(s), 1.0-3.0 (default 1.5)")
    p.add_argument("--seed", type=_seed, default=0, help="episode i uses seed SEED + i (default 0)")
    p.add_argument("--preset", choices=("cpu", "paper"), default="cpu",
                   help="cpu: short episodes sized for 2 cores; paper: the full protocol (default cpu)")
    p.add_argument("--traffic", choices=("protocol", "upstream"), default="protocol",
                   help="protocol: the paper's slow traffic; upstream: plain highway-v0 (default protocol)")
    p.add_argument("--batch", type=batch_int, default=None, help="samples per step (default: preset's)")
    p.add_argument("--iterations", type=iterations_int, default=None,
                   help="projection iterations (default: preset's)")
    p.add_argument("--duration", type=_positive_float, default=None, help="episode length in s (default: preset's)")
    p.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    p.add_argument("--step", choices=("safe", "published"), default="safe",
                   help="safe: safety candidates, the safe selection rule, road-wide grids (default); "
                        "published: the published code's planning step, for the paper's comparison")
    p.add_argument("--sim", metavar="FIELD=VALUE", type=_sim_change, action="append", default=[],
                   help="override a SimConfig field (repeatable), e.g. --sim prediction=braking; "
                        "stored in run.json")


def _add_ray_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--ray", metavar="ADDRESS", default=None,
                   help="run one episode per Ray task: 'local' (start a local cluster), 'auto' (a running "
                        "one) or a cluster address; needs pip install 'diffproj[ray]'")
    p.add_argument("--max-retries", type=retries_int, default=2,
                   help="resubmissions of an episode whose Ray worker died (default 2)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="diffproj", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    plan = sub.add_parser("plan", help="plan on scenes (built-in set if --scenes is not given)",
                          description="Exit status: 0 all planned, 1 a non-finite result (or --strict and a scene "
                                      "infeasible at t = 0), 2 bad input or nothing to plan, 3 internal error.")
    plan.error = types.MethodType(_one_line_error, plan)  # type: ignore[method-assign]
    plan.add_argument("--scenes", help="scene file (format: docs/scene-format.md)")
    plan.add_argument("--iterations", type=iterations_int, default=None,
                      help="projection iterations (default: the config's, 100)")
    plan.add_argument("--batch", type=batch_int, default=1000,
                      help="behavioural inputs per scene when the scene gives none, >= 1 and within the "
                           "memory cap (default 1000)")
    plan.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    plan.add_argument("--json", help="append one JSON Lines record per scene here; summary in FILE.summary.json")
    plan.add_argument("--strict", action="store_true",
                      help="exit 1 when a scene is infeasible at t = 0 (default: plan it, report it, exit 0)")
    plan.add_argument("--polish", action="store_true",
                      help="refine the chosen trajectory to a KKT point of the projection "
                           "(diffproj.projection.polish.polish; most accurate with --dtype float64)")
    plan.add_argument("--quiet", action="store_true", help="no progress bar")
    plan.set_defaults(func=_plan_command)

    bench = sub.add_parser("bench", help="drive highway-env episodes; resumable JSONL records and a summary")
    _add_driving_options(bench, multiple=True)
    bench.add_argument("--episodes", type=episodes_int, default=None,
                       help="episodes per planner, road and density (default: preset's, cpu 10)")
    bench.add_argument("--out", default="results/bench", help="output directory (default results/bench)")
    bench.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_ray_options(bench)
    bench.set_defaults(func=_guarded(_bench_command))

    report = sub.add_parser("report", help="plots (the paper's Fig. 5) from a bench directory, or a paired "
                                           "comparison of two (report A B)")
    report.add_argument("directory", help="a directory written by diffproj bench")
    report.add_argument("other", nargs="?", default=None,
                        help="a second bench directory: compare the two runs episode by episode on the same "
                             "seeds (compare.json, compare.txt)")
    report.add_argument("--out", default=None, help="where to put the output (default: the (first) directory)")
    report.add_argument("--collisions", action="store_true",
                        help="print what preceded each collision (the last 2 s, step by step) and count the "
                             "steps that drove a plan known to collide; writes collisions.{json,txt}")
    report.set_defaults(func=_guarded(_report_command))

    coll = sub.add_parser("collect", help="expert demonstrations (CEM planner) as resumable shards")
    _add_driving_options(coll, multiple=True, planner=False)
    coll.add_argument("--episodes", type=episodes_int, default=4, help="episodes per road and density (default 4)")
    coll.add_argument("--rounds", type=_positive_int, default=3, help="CEM rounds per step (default 3)")
    coll.add_argument("--out", default="data/expert", help="dataset directory (default data/expert)")
    coll.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_ray_options(coll)
    coll.set_defaults(func=_guarded(_collect_command))

    tr = sub.add_parser("train", help="train the CVAE (supervised) or MLP (self-supervised) through the projection")
    tr.add_argument("model", choices=("cvae", "mlp"))
    tr.add_argument("--data", required=True, help="dataset directory written by diffproj collect")
    tr.add_argument("--out", required=True, help="run directory: checkpoints, loss curve, final weights")
    tr.add_argument("--preset", choices=("cpu", "gpu"), default="cpu",
                    help="cpu: 3 x 256, batch 128; gpu: the paper's 4 x 2048, batch 8000")
    tr.add_argument("--no-projection", action="store_true", help="the ablation: train on the QP output only")
    tr.add_argument("--sim-preset", choices=("cpu", "paper"), default="cpu",
                    help="driving preset whose planner configuration (projection iterations, obstacle "
                         "ellipse, v_des) the training uses (default cpu)")
    tr.add_argument("--lanes", type=int, choices=(2, 4), default=4,
                    help="road whose planner configuration the training uses (default 4)")
    tr.add_argument("--density", type=_positive_float, default=1.5,
                    help="traffic density of that road (default 1.5)")
    tr.add_argument("--steps", type=steps_int, default=None)
    tr.add_argument("--unroll", type=iterations_int, default=None, help="projection iterations in the loss")
    tr.add_argument("--batch-size", type=batch_int, default=None)
    tr.add_argument("--learning-rate", type=_positive_float, default=None)
    tr.add_argument("--lane-weight", type=float, default=None,
                    help="MLP only: weight (1/m^2) of the lane-keeping term, which penalises planned "
                         "positions within 1 m of a road edge (default 0: none)")
    tr.add_argument("--gradient", choices=("unrolled", "implicit"), default=None,
                    help="unrolled (default): differentiate through the unrolled iterations; implicit: the "
                         "data term at the polished fixed point, by implicit differentiation (slower)")
    tr.add_argument("--seed", type=_seed, default=0)
    tr.add_argument("--quiet", action="store_true", help="no progress bar")
    tr.set_defaults(func=_guarded(_train_command))

    render = sub.add_parser("render", help="film one episode with the planned trajectories drawn on it")
    _add_driving_options(render, multiple=False)
    render.add_argument("--out", default="episode.gif", help="output .gif or .mp4 (default episode.gif)")
    render.set_defaults(func=_guarded(_render_command))
    for choice in sub.choices.values():  # every subcommand: bad flags give one line, exit 2
        choice.error = types.MethodType(_one_line_error, choice)  # type: ignore[method-assign]
    return parser


def _one_line_error(self: argparse.ArgumentParser, message: str):
    """argparse error as one line on stderr, exit status 2."""
    self.exit(2, f"{self.prog}: error: {message}\n")


def _seed(text: str) -> int:
    """A seed: an integer in [0, 2^32 - 1] (NumPy's and highway-env's range)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer seed, got {text!r}") from None
    if not 0 <= value < 2**32:
        raise argparse.ArgumentTypeError(f"seed must be in [0, 2^32 - 1], got {value}")
    return value


def main(argv: Sequence[str] | None = None) -> int:
    configure_cpu()  # the XLA settings and host-device split, before the first computation
    args = build_parser().parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
