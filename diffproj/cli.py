"""Command line: ``diffproj plan | bench | report | render | collect | train``.

``plan`` reads scenes in the shared JSON format; ``bench`` drives highway-env episodes and
appends one record per episode; ``report`` plots a bench directory; ``render`` films one
episode. Results are written incrementally and atomically, so an interrupted run keeps what
it had.
"""

from __future__ import annotations

import argparse
import sys
import types
from typing import Any, Sequence

from ._xla import configure_cpu
from .argtypes import (batch_int, detached_int, episodes_int, iterations_int, positive_int as _positive_int,
                       retries_int, steps_int)
from .commands._common import guarded
from .commands.driving import bench_command, collect_command, render_command, report_command, train_command
from .commands.plan import plan_command


def _planner_names() -> tuple[str, ...]:
    from .planners import PLANNER_NAMES

    return PLANNER_NAMES


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not value > 0 or value != value or value == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text}")
    return value


def _grid_share(text: str) -> float:
    """A fraction in [0, 1) (``planners.learned.check_grid_share``)."""
    from .planners.learned import check_grid_share

    try:
        return check_grid_share(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _shift_std(text: str) -> tuple[float, float]:
    """Two numbers >= 0, "SPEED,OFFSET" (``planners.learned.check_shift_std``)."""
    from .planners.learned import check_shift_std

    try:
        return check_shift_std(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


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
        p.add_argument("--weights", metavar="FILE", default=None,
                       help="learned planners: the network file (.eqx with its .json, written by diffproj "
                            "train) to load instead of the shipped one; its checksum is stored in run.json")
        p.add_argument("--grid-share", type=_grid_share, default=0.0, metavar="FRACTION",
                       help="learned planners: this fraction of each batch (0 to < 1) from the road-wide grid "
                            "of the grid planner, the rest from the network (default 0: the network only); "
                            "stored in run.json")
        p.add_argument("--shift-std", type=_shift_std, default=(0.0, 0.0), metavar="SPEED,OFFSET",
                       help="learned planners: standard deviations of one speed shift (m/s) and one lateral "
                            "shift (m) per sample, added to all its speed inputs and all its offsets (default "
                            "0,0: none); stored in run.json")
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
    plan.set_defaults(func=plan_command)

    bench = sub.add_parser("bench", help="drive highway-env episodes; resumable JSONL records and a summary")
    _add_driving_options(bench, multiple=True)
    bench.add_argument("--episodes", type=episodes_int, default=None,
                       help="episodes per planner, road and density (default: the preset's, cpu 50)")
    bench.add_argument("--out", default="results/bench", help="output directory (default results/bench)")
    bench.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_ray_options(bench)
    bench.set_defaults(func=guarded(bench_command))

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
    report.set_defaults(func=guarded(report_command))

    coll = sub.add_parser("collect", help="expert demonstrations (CEM planner) as resumable shards")
    _add_driving_options(coll, multiple=True, planner=False)
    coll.add_argument("--episodes", type=episodes_int, default=4, help="episodes per road and density (default 4)")
    coll.add_argument("--rounds", type=_positive_int, default=3, help="CEM rounds per step (default 3)")
    coll.add_argument("--out", default="data/expert", help="dataset directory (default data/expert)")
    coll.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_ray_options(coll)
    coll.set_defaults(func=guarded(collect_command))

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
    tr.add_argument("--detached", type=detached_int, default=None,
                    help="projection iterations run before the --unroll ones with their gradient stopped: the "
                         "loss is taken after detached + unroll iterations (default 0)")
    tr.add_argument("--batch-size", type=batch_int, default=None)
    tr.add_argument("--learning-rate", type=_positive_float, default=None)
    tr.add_argument("--lane-weight", type=float, default=None,
                    help="MLP only: weight (1/m^2) of the lane-keeping term, which penalises planned "
                         "positions within 1 m of a road edge (default 0: none)")
    tr.add_argument("--objective", choices=("residual-sum", "meta-cost"), default=None,
                    help="MLP only: meta-cost (default): the paper's c_res of the last iterate + w x "
                         "||xd - v_des||_2 (w: --meta-weight); residual-sum: c_res summed over the unrolled "
                         "iterations + 0.5 x RMS speed deviation")
    tr.add_argument("--meta-weight", type=float, default=None,
                    help="MLP, meta-cost objective: w (s/m) on ||xd - v_des||_2 (default 0.01)")
    tr.add_argument("--residual-weight", type=float, default=None,
                    help="CVAE only: s (1/m), weight of the residuals summed over the unrolled iterations "
                         "(default 0.05; 0: reconstruction and KL only)")
    tr.add_argument("--gradient", choices=("unrolled", "implicit"), default=None,
                    help="unrolled (default): differentiate through the unrolled iterations; implicit: the "
                         "data term at the polished fixed point, by implicit differentiation (slower)")
    tr.add_argument("--seed", type=_seed, default=0)
    tr.add_argument("--quiet", action="store_true", help="no progress bar")
    tr.set_defaults(func=guarded(train_command))

    render = sub.add_parser("render", help="film one episode with the planned trajectories drawn on it")
    _add_driving_options(render, multiple=False)
    render.add_argument("--out", default="episode.gif", help="output .gif or .mp4 (default episode.gif)")
    render.set_defaults(func=guarded(render_command))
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
