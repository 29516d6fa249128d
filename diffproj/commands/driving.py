"""``diffproj bench | report | render | collect | train``: the driving and learning
subcommands. Each returns its exit status (0, 1, 2); the parser wraps them so that a held run
directory is exit 2 and a bug exit 3 (diffproj/cli.py)."""

from __future__ import annotations

import argparse
import sys

from ..argtypes import memory_problem, seed_problem
from ._common import set_dtype


def _settings(args: argparse.Namespace):
    from ..sim.config import get_preset
    from ..sim.settings import BenchSettings

    return BenchSettings(preset=get_preset(args.preset), traffic=args.traffic, batch=args.batch,
                         iterations=args.iterations, duration=args.duration, dtype=args.dtype,
                         step=args.step, sim_changes=tuple(args.sim), weights=getattr(args, "weights", None),
                         grid_share=getattr(args, "grid_share", 0.0), shift_std=getattr(args, "shift_std", (0.0, 0.0)))


def _size_problem(args: argparse.Namespace, settings, episodes: int | None = None) -> str | None:
    """One line when the planning batch does not fit the memory cap or the seeds run past
    2^32 - 1 (diffproj/argtypes.py), else None."""
    batch = settings.planner_batch
    problem = memory_problem(batch, settings.dtype, what=f"--batch {batch}")
    return problem or (seed_problem(args.seed, episodes) if episodes is not None else None)


def _learned_option_problem(planners, settings) -> str | None:
    """One line when ``--grid-share`` is given for a planner that is not learned, or leaves no
    network sample in the batch, or ``--shift-std`` for one that is not learned, else None
    (``planners.learned.grid_share_problem``, ``shift_std_problem``)."""
    from ..planners.learned import grid_share_problem, shift_std_problem

    return (grid_share_problem(planners, settings.grid_share, settings.planner_batch, option="--grid-share")
            or shift_std_problem(planners, settings.shift_std, option="--shift-std"))


def _weights_problem(planners, weights: str) -> str | None:
    """One line when ``--weights`` is given for a planner that is not learned or whose network
    kind the file does not hold, else None."""
    from ..learn.weights import WeightsError, load_planner_model
    from ..planners import LEARNED_NAMES

    others = [p for p in planners if p not in LEARNED_NAMES]
    if others:
        return f"--weights applies to the learned planners {list(LEARNED_NAMES)} only, not to {others}"
    for name in planners:
        try:
            load_planner_model(name, weights)
        except WeightsError as exc:
            return f"--weights for {name}: {exc}"
    return None


def bench_command(args: argparse.Namespace) -> int:
    set_dtype(args.dtype)
    from ..bench.records import RecordFileError
    from ..bench.runner import jobs_for, run_bench
    from ..bench.summary import format_table, summarise
    from ..jobs import RayUnavailableError

    try:
        settings = _settings(args)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    problem = _learned_option_problem(args.planner, settings)
    if problem:
        print(f"error: {problem}", file=sys.stderr)
        return 2
    if settings.weights is not None:
        problem = _weights_problem(args.planner, settings.weights)
        if problem:
            print(f"error: {problem}", file=sys.stderr)
            return 2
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


def report_command(args: argparse.Namespace) -> int:
    from ..bench.records import RecordFileError
    from ..bench.report import compare_runs, make_report

    try:
        if args.collisions:
            from ..bench.forensic_report import collision_report
            from ..bench.report import load_records, records_dir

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


def render_command(args: argparse.Namespace) -> int:
    set_dtype(args.dtype)
    from ..bench.render import render_episode
    from ..bench.runner import build_planner

    try:
        settings = _settings(args)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    problem = _size_problem(args, settings) or _learned_option_problem([args.planner], settings) or (
        _weights_problem([args.planner], settings.weights) if settings.weights is not None else None)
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


def collect_command(args: argparse.Namespace) -> int:
    set_dtype(args.dtype)
    from ..jobs import RayUnavailableError
    from ..learn.collect import collect
    from ..learn.data import DatasetError
    from ..planners.cem import CEMConfig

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
    from ..learn.data import read_manifest

    shards = read_manifest(args.out)["shards"]
    print(f"{args.out}: {len(shards)} shards, {sum(s['rows'] for s in shards)} rows "
          f"({len(entries)} episodes collected now)")
    return 0


def train_command(args: argparse.Namespace) -> int:
    from ..learn.data import DatasetError
    from ..learn.train import TRAIN_PRESETS, export_weights, train
    from ..sim.config import get_preset
    from ..sim.settings import BenchSettings, planner_config

    only = {"mlp": ("--objective", "--meta-weight", "--lane-weight"), "cvae": ("--residual-weight",)}
    given = {"--objective": args.objective, "--meta-weight": args.meta_weight, "--lane-weight": args.lane_weight,
             "--residual-weight": args.residual_weight}
    for kind, flags in only.items():
        wrong = [f for f in flags if given[f] is not None and args.model != kind]
        if wrong:
            print(f"error: {', '.join(wrong)} belong(s) to the {kind} loss, not to {args.model}", file=sys.stderr)
            return 2
    cfg = TRAIN_PRESETS[args.preset].replace(kind=args.model, projection=not args.no_projection, seed=args.seed)
    changes = {k: v for k, v in (("steps", args.steps), ("unroll", args.unroll), ("detached", args.detached),
                                 ("batch_size", args.batch_size),
                                 ("learning_rate", args.learning_rate), ("gradient", args.gradient),
                                 ("lane_weight", args.lane_weight), ("objective", args.objective),
                                 ("meta_weight", args.meta_weight), ("residual_weight", args.residual_weight))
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
