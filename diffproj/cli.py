"""Command line: ``diffproj plan``.

Each subcommand reads scenes in the shared JSON format. Results can be written as JSON,
incrementally (after every scene, atomically), so an interrupted run keeps what it had.
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any, Sequence


def _set_dtype(name: str) -> None:
    import jax

    jax.config.update("jax_enable_x64", name == "float64")


def _plan_command(args: argparse.Namespace) -> int:
    _set_dtype(args.dtype)
    import jax
    import numpy as np
    from tqdm import tqdm

    from .behaviour import default_grid
    from .config import PlannerConfig, ProjectionConfig
    from .io import atomic_write_json
    from .planner import Planner, positions
    from .scene import SceneError, builtin_scenes, load_scenes

    proj = ProjectionConfig(iterations=args.iterations) if args.iterations is not None else ProjectionConfig()
    planner = Planner(PlannerConfig(projection=proj))
    kwargs = dict(max_obstacles=proj.max_obstacles, num_segments=planner.config.behaviour.num_segments,
                  default_v_des=planner.config.selection.v_des)
    failures: list[tuple[str, str]] = []
    try:
        if args.scenes:
            loaded = load_scenes(args.scenes, strict=False, **kwargs)
            specs, failures = loaded.specs, list(loaded.errors)
        else:
            specs = builtin_scenes(**kwargs)
    except SceneError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for label, msg in failures:
        print(f"skipped {label}: {msg}", file=sys.stderr)

    results: dict[str, Any] = {}
    dtype = np.dtype(args.dtype)
    header = (f"{'scene':28s} {'B':>5s} {'pick':>5s} {'obstacle':>9s} {'velocity':>9s} {'accel':>9s} "
              f"{'lane':>9s} {'c_res med':>9s} {'c_res p90':>9s} {'solve ms':>9s}")
    print(header)
    for spec in tqdm(specs, desc="plan", unit="scene", file=sys.stderr, disable=args.quiet):
        behaviours = spec.behaviour if spec.behaviour is not None else default_grid(spec.scene, args.batch)
        behaviours = np.asarray(behaviours, dtype=dtype)
        try:
            t0 = time.perf_counter()
            out = planner.plan(spec.scene, behaviours, name=spec.name)
            jax.block_until_ready(out)
            first = time.perf_counter() - t0
            t0 = time.perf_counter()
            out = planner.plan(spec.scene, behaviours, name=spec.name)
            jax.block_until_ready(out)
            solve = time.perf_counter() - t0
        except (ValueError, FloatingPointError) as exc:
            failures.append((spec.name, str(exc)))
            print(f"error {spec.name}: {exc}", file=sys.stderr)
            continue
        idx = int(out.selection.index)
        res = out.residual
        chosen = {k: float(np.asarray(v)[idx]) for k, v in res._asdict().items()}
        total = np.asarray(res.total)
        xy = np.asarray(positions(out.chosen, planner.config.basis))
        record = {
            "batch": int(behaviours.shape[0]),
            "iterations": planner.config.projection.iterations if args.iterations is None else args.iterations,
            "dtype": args.dtype,
            "chosen_index": idx,
            "chosen_behaviour": [float(v) for v in behaviours[idx]],
            "chosen_residual": chosen | {"total": float(total[idx])},
            "residual_batch": {"median": float(np.median(total)), "p90": float(np.percentile(total, 90)),
                               "min": float(total.min()), "max": float(total.max())},
            "solve_time_s": solve,
            "compile_time_s": max(first - solve, 0.0),
            "trajectory": {"t": [float(v) for v in np.asarray(planner.solver.matrices.t)],
                           "x": [float(v) for v in xy[:, 0]], "y": [float(v) for v in xy[:, 1]]},
        }
        results[spec.name] = record
        print(f"{spec.name:28s} {record['batch']:5d} {idx:5d} {chosen['obstacle']:9.2e} {chosen['velocity']:9.2e} "
              f"{chosen['acceleration']:9.2e} {chosen['lane']:9.2e} {record['residual_batch']['median']:9.2e} "
              f"{record['residual_batch']['p90']:9.2e} {1000 * solve:9.1f}")
        if args.json:
            atomic_write_json(args.json, results)
    if args.json:
        atomic_write_json(args.json, results)
    if failures:
        print(f"{len(failures)} scene(s) failed: " + ", ".join(name for name, _ in failures), file=sys.stderr)
        return 1
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="diffproj", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    plan = sub.add_parser("plan", help="plan on scenes (built-in set if --scenes is not given)")
    plan.add_argument("--scenes", help="scene file in the shared JSON format")
    plan.add_argument("--iterations", type=_positive_int, default=None,
                      help="projection iterations (default: the config's, 100)")
    plan.add_argument("--batch", type=_positive_int, default=1000,
                      help="behavioural inputs per scene when the scene gives none (default 1000)")
    plan.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    plan.add_argument("--json", help="write results here (one object per scene, keyed by name)")
    plan.add_argument("--quiet", action="store_true", help="no progress bar")
    plan.set_defaults(func=_plan_command)
    return parser


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {value}")
    return value


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
