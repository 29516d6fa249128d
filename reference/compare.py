"""How far is a batched projection solver from exact solvers?  ``python -m reference.compare``

For every scene (the built-in suite of reference/suite.py, or ``--scenes FILE.json``) and
each of its behavioural inputs:
  * QP: JAX against the independent QP built from its definition (reference.qp_independent:
    a wrong cost is caught), and against OSQP and Clarabel on the JAX QP's own matrices
    (reference.qp: the solution map, a second line);
  * the *reference* of the projection, from the problem alone (reference/multistart.py):
    obstacle-free, the Clarabel SOCP (certified global optimum); with obstacles, Ipopt from
    starts built from the problem (reference/starts.py: xi*, a braking profile, each lane
    centre with three longitudinal plans), then from the references of the scene's other
    samples (the same feasible set), the best solve the independent judge accepts.
    A reference solver that fails is retried with other settings; a problem still without
    one is listed as "no reference" and left out of the solver's criteria;
  * the *solver table*: the solver under test, judged by verify/judge.py (the constraints
    from their definitions; what the solver reports about itself is recorded, not used),
    against the reference, and Ipopt warm-started at its answer (a local-optimality check,
    never the reference);
  * the *production tables*: ``diffproj.planner.Planner.project`` as the planners run it
    (float32, planner mode, batch restarts, the judged inputs clipped and placed in a grid
    planning step's batch with its safety candidates), at the planning step of the paper
    preset (1000 x 100) and of the cpu preset (250 x 50, the stored driving tables'), judged
    the same way against the same references.

``--mode both`` (default) prints the solver table and the production tables, ``--mode
solver`` the first, ``--mode planner`` the others.
The solver under test is ``--solver NAME`` (``diffproj-polish``, the default: the fixed
ADMM iterations then ``diffproj.projection.polish.polish`` per sample, then every sample polished again
from its siblings' answers and a plan grid, ``diffproj.multistart.polish_batch``;
``diffproj-polish-local``, the per-sample part alone; ``diffproj``, ADMM only; ``diffproj-solve``;
``paper``) or ``--solver module:function`` following the protocol of reference/solvers.py
(docs/solver-plugins.md). Criteria (verify/tolerances_reference.py, diffproj/tolerances.py):
  * references: >= REFERENCE_COVERAGE of the obstacle samples have one;
  * solver headline: among the obstacle samples with a reference, the share where the
    answer is converged (judged feasible) with an objective <= IPOPT_OBJECTIVE_RATIO x the
    reference must be >= IPOPT_PASS_FRACTION;
  * obstacle-free: SOCP objective gap <= SOCP_OBJECTIVE_GAP and judged feasible on every
    sample with a reference;
  * warm start: Ipopt moves converged answers by <= IPOPT_WARM_START_MOVE on at least
    IPOPT_WARM_START_FRACTION of them;
  * production: per preset, the share judged feasible >= PRODUCTION_FEASIBLE (the share
    within IPOPT_OBJECTIVE_RATIO and the objective ratio are printed, with no goal);
  * QP: distances within the dtype's qp_solution tolerance.
A scene infeasible at t = 0 is listed as such and left out of the criteria.
``--references FILE`` keeps the references in a JSON Lines file (reused by later runs on
the same problems, and by a resumed one). The built-in suite's references ship in
reference/data/suite_references.jsonl and are reused unless ``--solve-references``; a stored
reference counts only if the judge accepts it for the problem at hand (feasible, its
objective recomputed), so the store saves time and cannot change a verdict.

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
import traceback
from typing import Callable

from verify import tolerances_reference as TOL

SCENE_DOC = "docs/scene-format.md"


# the scores, the references and the printed tables: reference/scoring.py
from .scoring import ReferenceStore, compare_scene, print_summary, summarise  # noqa: E402,F401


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

    guarded.warm_up = getattr(solver, "warm_up", True)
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
                    help="solver under test: diffproj-polish (default: ADMM then polish, from many starts), "
                         "diffproj-polish-local (ADMM then polish, each sample on its own), diffproj (ADMM only), "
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
    ap.add_argument("--limit", type=int_at_least(1), default=None, help="only the first N scenes (after --skip)")
    ap.add_argument("--skip", type=int_at_least(0), default=0,
                    help="leave out the first N scenes (with --limit, runs can split the suite between processes, "
                         "each with its own --references file)")
    ap.add_argument("--seed", type=int_at_least(0), default=0)
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    ap.add_argument("--mode", choices=("both", "solver", "planner"), default="both",
                    help="tables: both (default), solver (the --solver table) or planner (the production "
                         "projection at the paper and cpu presets: Planner.project, float32, planner mode, "
                         "restarts)")
    ap.add_argument("--references", metavar="FILE",
                    help="keep the references in this JSON Lines file: reused when a later run meets the same "
                         "problem (resume, another solver), new ones appended")
    ap.add_argument("--solve-references", action="store_true",
                    help="solve every reference again instead of reusing the shipped ones of the built-in suite "
                         "(reference/data/suite_references.jsonl; reused only where the judge accepts them)")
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
    specs = specs[args.skip:]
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
    tables = {"both": ("solver", "production"), "solver": ("solver",), "planner": ("production",)}[args.mode]
    from .scoring import SUITE_REFERENCES

    store = ReferenceStore(args.references, seeds=() if args.solve_references else (SUITE_REFERENCES,))
    try:
        if writer:
            for name, msg in skipped:
                writer.append({"scene": name, "status": "skipped", "error": msg})
        for spec in tqdm(specs, desc="compare", unit="scene", file=sys.stderr, disable=args.quiet):
            try:
                rec = compare_scene(spec, iterations=args.iterations, dtype=args.dtype, samples=args.samples,
                                    seed=args.seed, max_wall_time_s=args.max_wall_time,
                                    max_iter=args.ipopt_max_iter, solver=solver, store=store, tables=tables)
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
        summary = summarise(records, skipped, dtype=args.dtype)
        nothing = summary["scenes_judged"] == 0
        summary.update(solver=label, iterations=args.iterations, dtype=args.dtype, mode=args.mode,
                       references_reused=store.reused, references_rejected=store.rejected,
                       ipopt_max_iter=args.ipopt_max_iter, ipopt_max_wall_time_s=args.max_wall_time,
                       exit_status=1 if summary["failing"] else 2 if (skipped or nothing) else 0)
        if writer:
            writer.finish(summary)
    finally:
        if writer:
            writer.close()
    print_summary(summary, label, args.dtype)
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
    from diffproj import configure_cpu

    configure_cpu()  # before the first JAX computation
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
