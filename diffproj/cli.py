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


def _planner_names() -> tuple[str, ...]:
    from .planners import PLANNER_NAMES

    return PLANNER_NAMES


def _settings(args: argparse.Namespace):
    from .bench.runner import BenchSettings
    from .sim.config import get_preset

    return BenchSettings(preset=get_preset(args.preset), traffic=args.traffic, batch=args.batch,
                         iterations=args.iterations, duration=args.duration, dtype=args.dtype)


def _bench_command(args: argparse.Namespace) -> int:
    _set_dtype(args.dtype)
    from .bench.records import RecordFileError
    from .bench.runner import jobs_for, run_bench
    from .bench.summary import format_table, summarise

    settings = _settings(args)
    episodes = args.episodes or settings.preset.episodes
    jobs = jobs_for(args.planner, args.lanes, args.density, episodes, args.seed)
    try:
        records = run_bench(jobs, settings, args.out, progress=not args.quiet, ray_address=args.ray,
                            max_retries=args.max_retries)
    except (ValueError, RecordFileError, RuntimeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(format_table(summarise(records)))
    print(f"records: {args.out}/episodes.jsonl; summary: {args.out}/summary.json, summary.csv")
    return 0


def _report_command(args: argparse.Namespace) -> int:
    from .bench.records import RecordFileError
    from .bench.report import compare_runs, make_report

    try:
        if args.other is not None:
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
    from .learn.collect import collect
    from .learn.data import DatasetError
    from .planners.cem import CEMConfig

    settings = _settings(args)
    try:
        entries = collect(args.out, settings, lanes=args.lanes, densities=args.density,
                          episodes=args.episodes, seed=args.seed, cem=CEMConfig(rounds=args.rounds),
                          progress=not args.quiet, ray_address=args.ray, max_retries=args.max_retries)
    except (DatasetError, RuntimeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    from .learn.data import read_manifest

    shards = read_manifest(args.out)["shards"]
    print(f"{args.out}: {len(shards)} shards, {sum(s['rows'] for s in shards)} rows "
          f"({len(entries)} episodes collected now)")
    return 0


def _train_command(args: argparse.Namespace) -> int:
    from .bench.runner import BenchSettings, planner_config
    from .learn.data import DatasetError
    from .learn.train import TRAIN_PRESETS, export_weights, train
    from .sim.config import get_preset

    cfg = TRAIN_PRESETS[args.preset].replace(kind=args.model, projection=not args.no_projection, seed=args.seed)
    changes = {k: v for k, v in (("steps", args.steps), ("unroll", args.unroll), ("batch_size", args.batch_size),
                                 ("learning_rate", args.learning_rate)) if v is not None}
    cfg = cfg.replace(**changes)
    pconf = planner_config(BenchSettings(preset=get_preset("cpu")), 4, 1.5)
    try:
        result = train(args.data, args.out, cfg, pconf, progress=not args.quiet)
    except (DatasetError, ValueError, FloatingPointError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    name = f"{args.model}{'' if cfg.projection else '-noproj'}"
    command = "diffproj train " + " ".join(sys.argv[2:]) if len(sys.argv) > 2 else "diffproj train"
    path = export_weights(args.out, name, result, cfg, {"data": str(args.data), "command": command})
    last = result["history"][-1]
    print(f"{path}: {result['steps']} steps, final loss {last['loss']:.4g}"
          + (f", validation loss {last['val_loss']:.4g}" if "val_loss" in last else ""))
    return 0


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not value > 0 or value != value or value == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text}")
    return value


def _add_driving_options(p: argparse.ArgumentParser, *, multiple: bool, planner: bool = True) -> None:
    nargs = "+" if multiple else None
    if planner:
        p.add_argument("--planner", nargs=nargs, choices=_planner_names(), required=True,
                       help="planner(s): " + ", ".join(_planner_names()))
    p.add_argument("--lanes", nargs=nargs, type=int, choices=(2, 4), default=[4] if multiple else 4,
                   help="road type(s): 2 or 4 lanes (default 4)")
    p.add_argument("--density", nargs=nargs, type=_positive_float, default=[1.5] if multiple else 1.5,
                   help="highway-env vehicles_density value(s), 1.0-3.0 (default 1.5)")
    p.add_argument("--seed", type=int, default=0, help="episode i uses seed SEED + i (default 0)")
    p.add_argument("--preset", choices=("cpu", "paper"), default="cpu",
                   help="cpu: short episodes sized for 2 cores; paper: the full protocol (default cpu)")
    p.add_argument("--traffic", choices=("protocol", "upstream"), default="protocol",
                   help="protocol: the paper's slow traffic; upstream: plain highway-v0 (default protocol)")
    p.add_argument("--batch", type=_positive_int, default=None, help="samples per step (default: preset's)")
    p.add_argument("--iterations", type=_positive_int, default=None,
                   help="projection iterations (default: preset's)")
    p.add_argument("--duration", type=_positive_float, default=None, help="episode length in s (default: preset's)")
    p.add_argument("--dtype", choices=("float32", "float64"), default="float32")


def _add_ray_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--ray", metavar="ADDRESS", default=None,
                   help="run one episode per Ray task: 'local' (start a local cluster), 'auto' (a running "
                        "one) or a cluster address; needs pip install 'diffproj[ray]'")
    p.add_argument("--max-retries", type=int, default=2,
                   help="resubmissions of an episode whose Ray worker died (default 2)")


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

    bench = sub.add_parser("bench", help="drive highway-env episodes; resumable JSONL records and a summary")
    _add_driving_options(bench, multiple=True)
    bench.add_argument("--episodes", type=_positive_int, default=None,
                       help="episodes per planner, road and density (default: preset's, cpu 10)")
    bench.add_argument("--out", default="results/bench", help="output directory (default results/bench)")
    bench.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_ray_options(bench)
    bench.set_defaults(func=_bench_command)

    report = sub.add_parser("report", help="plots (the paper's Fig. 5) from a bench directory, or a paired "
                                           "comparison of two (report A B)")
    report.add_argument("directory", help="a directory written by diffproj bench")
    report.add_argument("other", nargs="?", default=None,
                        help="a second bench directory: compare the two runs episode by episode on the same "
                             "seeds (compare.json, compare.txt)")
    report.add_argument("--out", default=None, help="where to put the output (default: the (first) directory)")
    report.set_defaults(func=_report_command)

    coll = sub.add_parser("collect", help="expert demonstrations (CEM planner) as resumable shards")
    _add_driving_options(coll, multiple=True, planner=False)
    coll.add_argument("--episodes", type=_positive_int, default=4, help="episodes per road and density (default 4)")
    coll.add_argument("--rounds", type=_positive_int, default=3, help="CEM rounds per step (default 3)")
    coll.add_argument("--out", default="data/expert", help="dataset directory (default data/expert)")
    coll.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_ray_options(coll)
    coll.set_defaults(func=_collect_command)

    tr = sub.add_parser("train", help="train the CVAE (supervised) or MLP (self-supervised) through the projection")
    tr.add_argument("model", choices=("cvae", "mlp"))
    tr.add_argument("--data", required=True, help="dataset directory written by diffproj collect")
    tr.add_argument("--out", required=True, help="run directory: checkpoints, loss curve, final weights")
    tr.add_argument("--preset", choices=("cpu", "gpu"), default="cpu",
                    help="cpu: 3 x 256, batch 128; gpu: the paper's 4 x 2048, batch 8000")
    tr.add_argument("--no-projection", action="store_true", help="the ablation: train on the QP output only")
    tr.add_argument("--steps", type=_positive_int, default=None)
    tr.add_argument("--unroll", type=_positive_int, default=None, help="projection iterations in the loss")
    tr.add_argument("--batch-size", type=_positive_int, default=None)
    tr.add_argument("--learning-rate", type=_positive_float, default=None)
    tr.add_argument("--seed", type=int, default=0)
    tr.add_argument("--quiet", action="store_true", help="no progress bar")
    tr.set_defaults(func=_train_command)

    render = sub.add_parser("render", help="film one episode with the planned trajectories drawn on it")
    _add_driving_options(render, multiple=False)
    render.add_argument("--out", default="episode.gif", help="output .gif or .mp4 (default episode.gif)")
    render.set_defaults(func=_render_command)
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
