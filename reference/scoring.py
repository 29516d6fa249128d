"""The scores of ``python -m reference.compare``: per-scene records, the summary with its
criteria, and the printed tables.

Every verdict comes from the independent judge (verify/judge.py) and from references that
never saw the answer they judge (reference/multistart.py): what a solver reports about
itself (its residual) is recorded, never used.

The tables:

* **solver** (``--solver``, default ``diffproj-polish``: float64, ``--iterations`` ADMM
  iterations then the polish): per obstacle sample the answer is *converged* when the
  judge finds it feasible (float64 bounds, or float32 with ``--dtype float32``); the
  headline is the share of the obstacle samples with a reference that are converged and
  within IPOPT_OBJECTIVE_RATIO of it. Obstacle-free samples must meet the SOCP optimum.
  Ipopt warm-started at a converged answer must barely move it (a local-optimality check).
* **production** (``diffproj.planner.Planner.project`` as the planners run it: float32,
  planner mode (``ExecutionConfig.history`` False), batch restarts; each scene's judged
  samples, clipped to their ranges as every sampler clips its inputs, projected in the batch
  of a grid planning step: the road grid and the safety candidates), one table per preset of
  TOL.PRODUCTION_PRESETS (paper 1000 x 100 with the penalties of TOL.PRODUCTION_CHANGES,
  cpu 250 x 50): share feasible (judge, float32
  bounds), share within IPOPT_OBJECTIVE_RATIO of the reference, objective ratio and distance
  to the reference; the goals are PRODUCTION_* of verify/tolerances_reference.py (None:
  printed, not judged).

References: the share of obstacle samples that have one must be >= REFERENCE_COVERAGE; the
samples without one are named and left out of every table's criteria.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections import Counter
from pathlib import Path
from typing import Any, Callable, NamedTuple

import numpy as np

from verify import tolerances_reference as TOL

#: version of the reference design (starts, settings, acceptance): part of every stored key
REFERENCE_DESIGN = "multistart-1"
SIBLING_DESIGN = "siblings-1"
#: decimals (m, m/s, m/s^2 and coefficients) to which problem data are rounded in the keys
KEY_DECIMALS = 6
#: the built-in suite's references (python -m reference.compare --references this file
#: regenerates missing ones; ``reference.store_suite`` rebuilds it from scratch)
SUITE_REFERENCES = Path(__file__).parent / "data" / "suite_references.jsonl"


def _rel(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b)) / max(1.0, float(np.max(np.abs(b)))))


def _stats(values) -> dict[str, float | int]:
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], dtype=np.float64)
    if v.size == 0:
        return {"count": 0}
    return {"count": int(v.size), "median": float(np.median(v)), "p95": float(np.percentile(v, 95)),
            "max": float(np.max(v))}


def _fraction(num: int, den: int) -> float | None:
    return num / den if den else None


def within_ratio(objective: float, reference: float) -> bool:
    """objective <= IPOPT_OBJECTIVE_RATIO x reference (+ OBJECTIVE_FLOOR, so that a reference
    of ~0, an anchor that is feasible already, is met by an answer that stays there)."""
    return bool(np.isfinite(objective) and objective <= TOL.IPOPT_OBJECTIVE_RATIO * reference + TOL.OBJECTIVE_FLOOR)


def ratio(objective: float, reference: float) -> float | None:
    """objective / reference, formed only for references above OBJECTIVE_FLOOR."""
    return float(objective / reference) if reference > TOL.OBJECTIVE_FLOOR and np.isfinite(objective) else None


def lower_than(objective: float, reference: float) -> bool:
    """Strictly better than the reference beyond rounding (1e-6 relative, OBJECTIVE_FLOOR absolute)."""
    return bool(objective < reference - 1e-6 * max(1.0, reference) - TOL.OBJECTIVE_FLOOR)


# ------------------------------------------------------------------------------ references
class ReferenceStore:
    """References kept in a JSON Lines file (``--references FILE``): one line per problem,
    keyed by the problem's data (anchor, scene, limits, basis and behaviour configs, Ipopt
    limits) and REFERENCE_DESIGN, so a rerun (resumed, another solver, another table) reuses
    what was solved and never mixes problems. Without a file the store lives in memory.

    ``seeds``: further files read but never written, e.g. ``SUITE_REFERENCES`` (the built-in
    suite's references, shipped with the package so that the default run need not solve them
    again). Wherever it comes from, a stored reference is used only if the independent judge
    accepts its xi for the problem at hand (``reference_for``): a store can save time, never
    change a verdict. Array data enter the key rounded to KEY_DECIMALS, so that last-bit
    differences between machines (the anchors come from a float64 matmul) find the same key."""

    def __init__(self, path: str | Path | None = None, seeds: tuple = ()):
        self.path = Path(path) if path else None
        self.entries: dict[str, dict] = {}
        self.reused = 0
        self.rejected = 0
        for source in (*seeds, self.path):
            if source is None or not Path(source).exists():
                continue
            for line in Path(source).read_text().splitlines():
                if line.strip():
                    try:
                        rec = json.loads(line)
                    except json.JSONDecodeError:  # a torn last line from an interrupted run
                        continue
                    self.entries[rec["key"]] = rec

    @staticmethod
    def digest(h, arr) -> None:
        """Feed ``arr`` to hash ``h`` rounded to KEY_DECIMALS (negative zero folded to zero)."""
        a = np.round(np.asarray(arr, np.float64), KEY_DECIMALS) + 0.0
        h.update(np.ascontiguousarray(a).tobytes())

    @staticmethod
    def key(xi_star, scene, config, kind: str, limits: tuple) -> str:
        from diffproj.config import BasisConfig, BehaviourConfig

        h = hashlib.sha256()
        ReferenceStore.digest(h, xi_star)
        mask = np.asarray(scene.mask, np.float64) > 0.5
        for arr in (scene.ego, scene.lanes, np.asarray(scene.obstacles, np.float64)[mask]):
            ReferenceStore.digest(h, arr)
        text = repr((kind, REFERENCE_DESIGN, float(config.problem.ellipse_a), float(config.problem.ellipse_b), float(config.problem.v_min),
                     float(config.problem.v_max), float(config.problem.a_max), BasisConfig(), BehaviourConfig(), limits))
        h.update(text.encode())
        return h.hexdigest()[:32]

    def get(self, key: str, xi_star=None, scene=None, config=None):
        """The stored reference of ``key``, or None. With the problem (``xi_star``, ``scene``,
        ``config``) given, a solved reference is returned only if the judge accepts its xi
        (``multistart.accept``) and its objective is 1/2 ||xi - xi*||^2 to 1e-9 relative;
        otherwise it counts as ``rejected`` and None is returned (the caller solves again)."""
        from .multistart import Reference, accept

        rec = self.entries.get(key)
        if rec is None:
            return None
        xi = None if rec["xi"] is None else np.asarray(rec["xi"], np.float64)
        objective = float("nan") if rec["objective"] is None else float(rec["objective"])
        if xi_star is not None and rec["status"] == "solved":
            ok = xi is not None and accept(xi, scene, config)[0]
            if ok:
                own = 0.5 * float(np.sum((xi - np.asarray(xi_star, np.float64).reshape(-1)) ** 2))
                ok = abs(own - objective) <= 1e-9 * max(1.0, abs(own))
            if not ok:
                self.rejected += 1
                return None
        self.reused += 1
        attempts = [{k: (float("nan") if v is None and k in ("objective", "violation", "time_s") else v)
                     for k, v in a.items()} for a in rec["attempts"]]
        return Reference(rec["status"], xi, objective, rec["source"], attempts, rec["time_s"])

    def put(self, key: str, ref) -> None:
        rec = {"key": key, "status": ref.status, "objective": ref.objective if np.isfinite(ref.objective) else None,
               "source": ref.source, "xi": None if ref.xi is None else [float(v) for v in ref.xi],
               "attempts": ref.attempts, "time_s": ref.time_s}
        self.entries[key] = rec
        if self.path:
            with self.path.open("a") as fh:
                fh.write(json.dumps(_clean(rec), allow_nan=False) + "\n")


def _clean(value):
    """``value`` with NumPy scalars as Python numbers and NaN/inf as None (strict JSON)."""
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        value = value.item()
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def reference_for(xi_star, scene, config, *, obstacle_free: bool, store: ReferenceStore,
                  max_wall_time_s: float, max_iter: int):
    """The reference of one problem, from ``store`` or solved (and stored)."""
    from .multistart import nonconvex_reference, obstacle_free_reference

    kind = "obstacle_free" if obstacle_free else "nonconvex"
    key = ReferenceStore.key(xi_star, scene, config, kind, (float(max_wall_time_s), int(max_iter)))
    ref = store.get(key, xi_star, scene, config)
    if ref is None:
        solve = obstacle_free_reference if obstacle_free else nonconvex_reference
        ref = solve(xi_star, scene, config, max_wall_time_s=max_wall_time_s, max_iter=max_iter)
        store.put(key, ref)
    return ref


def scene_references(xi_stars, scene, config, *, obstacle_free: bool, store: ReferenceStore,
                     max_wall_time_s: float, max_iter: int) -> list:
    """The references of all problems (anchors xi_stars (S, 2n)) of one scene: each from its
    own starts (``reference_for``), then, with obstacles, improved from the other problems'
    references (``multistart.sibling_reference``: the same feasible set); both passes stored."""
    import hashlib

    from .multistart import sibling_reference

    first = [reference_for(x, scene, config, obstacle_free=obstacle_free, store=store,
                           max_wall_time_s=max_wall_time_s, max_iter=max_iter) for x in xi_stars]
    if obstacle_free:
        return first
    out = []
    for j, (x, base) in enumerate(zip(xi_stars, first)):
        siblings = [(f"sibling {k} ({ref.source})", ref.xi) for k, ref in enumerate(first) if k != j and ref.solved]
        if not siblings:
            out.append(base)
            continue
        h = hashlib.sha256(SIBLING_DESIGN.encode())
        h.update(ReferenceStore.key(x, scene, config, "nonconvex", (float(max_wall_time_s), int(max_iter))).encode())
        for label, xi in siblings:
            h.update(label.encode())
            ReferenceStore.digest(h, xi)
        key = h.hexdigest()[:32]
        ref = store.get(key, x, scene, config)
        if ref is None:
            ref = sibling_reference(x, scene, config, base, siblings, max_wall_time_s=max_wall_time_s,
                                    max_iter=max_iter)
            store.put(key, ref)
        out.append(ref)
    return out


# ------------------------------------------------------------------------------ production
#: the production tables: summary / record key -> preset (TOL.PRODUCTION_PRESETS)
PRODUCTION_TABLES = {"production": "paper", "production_cpu": "cpu"}


def production_config(config, preset: str = "paper", *, iterations: int | None = None, changes=None):
    """The planners' projection: ``config``'s problem (ellipse, limits) and penalties with
    ``preset``'s projection changes over them (TOL.PRODUCTION_CHANGES: the paper preset's
    penalties), at the iterations of its planning step (TOL.PRODUCTION_PRESETS), in planner mode
    (no per-iteration history). For probes, ``iterations`` replaces the preset's count and
    ``changes`` ((field, value) pairs; () keeps ``config``'s values) the preset's changes."""
    iterations = TOL.PRODUCTION_PRESETS[preset][1] if iterations is None else int(iterations)
    changes = TOL.PRODUCTION_CHANGES[preset] if changes is None else tuple(changes)
    return config.updated(**dict(changes), iterations=iterations, history=False)


def production_batch(scene, behaviours: np.ndarray, config, size: int = TOL.PRODUCTION_PRESETS["paper"][0]):
    """(inputs (size, 2m), safety (S, 2m) or None, clipped (S_judged,) bool): the batch of a
    grid planning step (``diffproj.planners.grid``) with the judged inputs in its first rows.

    As every sampler does, the inputs are clipped to their ranges (speeds to [0, v_max], offsets
    to the lanes: ``clipped`` says which judged inputs that changed); the rows after them are the
    grid planner's road grid, and the safety candidates (``diffproj.safety``) take the rows
    before the last one (``Planner.place_rows``), as in every planning step. A snapshot has no
    previous plan, so there is no warm-start row (the grid planner has none by default either)."""
    from diffproj.behaviour import clip_behaviour, grid_inputs
    from diffproj.config import PlannerConfig, SafetyConfig
    from diffproj.safety import safety_behaviours

    pconf = PlannerConfig(projection=config)
    m = pconf.behaviour.num_segments
    v_max = config.problem.v_max
    behaviours = np.asarray(behaviours, np.float64)
    judged = clip_behaviour(behaviours, scene.lanes, v_max, m)
    clipped = np.any(judged != behaviours, axis=1)
    rest = size - behaviours.shape[0]
    if rest > 0:
        grid = clip_behaviour(grid_inputs(scene, rest, "road", v_max, config=pconf.behaviour), scene.lanes, v_max, m)
        grid = grid[np.arange(rest) % grid.shape[0]]
        judged = np.concatenate([judged, grid], axis=0)
    safety = None
    # the safety rows replace the grid's last rows (never a judged one) and need a batch of count + 2
    if pconf.safety.candidates and rest >= SafetyConfig.count + 1:
        safety = safety_behaviours(scene, pconf.safety, pconf.behaviour)
    return judged, safety, clipped


class ProductionRun(NamedTuple):
    """What ``production_projection`` returns: the judged rows first, then the whole batch."""

    xi: np.ndarray  # (S, 2n) float32 answers of the judged inputs
    xi_star: np.ndarray  # (S, 2n) float32 their anchors (after clipping)
    restarted: np.ndarray  # (S,) bool
    clipped: np.ndarray  # (S,) bool: the input was clipped to its ranges
    batch_xi: np.ndarray  # (B, 2n) float32 answers of every row of the planning step's batch
    safety_rows: tuple  # the rows of the safety candidates in the batch (empty without them)


def drawn_inputs(specs) -> list[tuple[Any, np.ndarray]]:
    """(scene, inputs (S, 2m)) of every spec with obstacles, the inputs drawn as compare draws
    them (``drawn_behaviours``, 4 per scene, seed 0): a scene set never compared, judged
    without references."""
    return [(s.scene, drawn_behaviours(s, 4, 0)) for s in specs if np.asarray(s.scene.mask).any()]


def stored_inputs(run: Path | str, scenes: dict) -> list[tuple[Any, np.ndarray, np.ndarray]]:
    """(scene, inputs (S, 2m), has_reference (S,) bool) of every scene with obstacles in a
    stored compare run (``--json`` JSON Lines), ``scenes`` mapping its scene names to specs:
    the judged inputs, to project again without the references."""
    out = []
    for line in Path(run).read_text().splitlines():
        rec = json.loads(line) if line.strip() else {}
        if not rec.get("samples") or rec["obstacle_free"]:
            continue
        samples = rec["samples"]
        out.append((scenes[rec["scene"]].scene, np.asarray([s["behaviour"] for s in samples], np.float64),
                    np.asarray([s.get("reference_objective") is not None for s in samples])))
    return out


_PRODUCTION_FNS: dict = {}


def production_projection(scene, behaviours: np.ndarray, config, preset: str = "paper", *,
                          iterations: int | None = None, changes=None) -> ProductionRun:
    """The judged ``behaviours`` (S, 2m) projected by ``Planner.project`` in float32 (x64 off,
    as when driving), in the batch of a grid planning step (``production_batch``) at
    ``preset``'s batch, iterations and penalties (``production_config``; ``iterations`` and
    ``changes`` override them): a ``ProductionRun``."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    from diffproj.config import PlannerConfig
    from diffproj.planner import Planner
    from diffproj.safety import safety_rows

    pconf = production_config(config, preset, iterations=iterations, changes=changes)
    batch, safety, clipped = production_batch(scene, behaviours, pconf, size=TOL.PRODUCTION_PRESETS[preset][0])
    with jax.enable_x64(False):
        fn = _PRODUCTION_FNS.get(pconf)
        if fn is None:
            planner = Planner(PlannerConfig(projection=pconf))

            @eqx.filter_jit
            def fn(sc, p, safe):
                xs = planner.behaviour_anchors(sc, p)
                xs, _ = planner.place_rows(sc, xs, safety=safe)
                state, restarted = planner.project(sc, xs)
                return state.xi, xs, restarted

            _PRODUCTION_FNS[pconf] = fn
        sc = type(scene)(*(jnp.asarray(np.asarray(a, np.float64), jnp.float32) for a in scene))
        safe = None if safety is None else jnp.asarray(safety, jnp.float32)
        xi, xs, restarted = fn(sc, jnp.asarray(batch, jnp.float32), safe)
        xi, xs, restarted = (np.asarray(a) for a in jax.block_until_ready((xi, xs, restarted)))
    s, rows = behaviours.shape[0], xi.shape[0]
    placed = () if safety is None else tuple(safety_rows(rows, safety.shape[0]))
    return ProductionRun(xi[:s], xs[:s], restarted[:s], clipped, xi, placed)


# ------------------------------------------------------------------------------ one scene
def drawn_behaviours(spec, samples: int, seed: int) -> np.ndarray:
    """The behavioural inputs (S, 2m) compare judges on ``spec``: its own, or ``samples`` of
    the 200-input default grid drawn without replacement with ``seed``."""
    if spec.behaviour is not None:
        return spec.behaviour
    from diffproj.behaviour import default_grid

    grid = default_grid(spec.scene, 200)
    rng = np.random.default_rng(seed)
    return grid[rng.choice(grid.shape[0], size=min(samples, grid.shape[0]), replace=False)]


def _verdict_record(v) -> dict[str, Any]:
    return {"feasible": v.feasible, "violation": v.violation, "equality": v.equality, "groups": v.groups}


def compare_scene(spec, *, iterations: int, dtype: str, samples: int, seed: int,
                  max_wall_time_s: float = TOL.IPOPT_MAX_WALL_TIME_S, max_iter: int = TOL.IPOPT_MAX_ITER,
                  config=None, solver: Callable | None = None, store: ReferenceStore | None = None,
                  tables: tuple[str, ...] = ("solver", "production")) -> dict[str, Any]:
    """All comparisons for one scene; returns a JSON-ready record (``failures`` lists the
    per-scene criteria that failed). ``solver`` follows reference/solvers.py's protocol;
    ``tables`` chooses the solver table, the production table or both."""
    import jax
    import jax.numpy as jnp

    from diffproj.config import AdmmConfig, ProjectionConfig
    from diffproj.feasibility import start_conflicts
    from diffproj.qp import BehaviouralQP
    from diffproj.tolerances import tolerances_for

    from verify.judge import judge, judge_batch

    from .ipopt import ipopt_verdict, solve_projection_ipopt
    from .multistart import accept
    from .qp import solve_qp_reference
    from .qp_independent import qp_cost, solve_qp_independent
    from .solvers import diffproj_polish_solver

    config = config or ProjectionConfig(admm=AdmmConfig(iterations=iterations))
    solver = solver or diffproj_polish_solver
    store = store if store is not None else ReferenceStore()
    tol = tolerances_for(dtype)
    qp = BehaviouralQP()
    p_np = drawn_behaviours(spec, samples, seed)
    scene = spec.scene
    num_obstacles = int(np.sum(scene.mask))
    obstacle_free = num_obstacles == 0
    conflicts = start_conflicts(scene, config)
    rec: dict[str, Any] = {"batch": int(p_np.shape[0]), "obstacles": num_obstacles, "obstacle_free": obstacle_free,
                           "infeasible_start": conflicts or None, "tables": list(tables), "samples": [],
                           "failures": []}

    # the anchors in float64 (the problems the references solve) and in the run's dtype
    with jax.enable_x64(True):
        qp64 = jax.jit(lambda pp: qp.solve(pp, jnp.asarray(scene.ego, jnp.float64)))
        xi_star64 = np.asarray(qp64(jnp.asarray(p_np, jnp.float64)), np.float64)
    p = jnp.asarray(p_np, dtype)
    qp_fn = jax.jit(lambda pp: qp.solve(pp, jnp.asarray(scene.ego, dtype)))
    xi_star = np.asarray(jax.block_until_ready(qp_fn(p)))
    t0 = time.perf_counter()
    jax.block_until_ready(qp_fn(p))
    rec["jax_qp_time_s"] = (time.perf_counter() - t0) / p.shape[0]

    if "solver" in tables:
        if getattr(solver, "warm_up", True):  # compilation is not timed
            solver(xi_star, scene, iterations, config)
        t0 = time.perf_counter()
        xi_out, reported = solver(xi_star, scene, iterations, config)
        rec["jax_projection_time_s"] = (time.perf_counter() - t0) / p.shape[0]
        xi_out = np.asarray(xi_out, np.float64)
        reported = np.asarray(reported, np.float64).reshape(-1)
        if xi_out.shape != xi_star.shape or reported.shape != (xi_star.shape[0],):
            raise TypeError(f"solver returned xi {xi_out.shape} and residual {reported.shape}, "
                            f"expected {xi_star.shape} and ({xi_star.shape[0]},)")
    if "production" in tables:
        t0 = time.perf_counter()
        production = {key: production_projection(scene, p_np, config, preset)
                      for key, preset in PRODUCTION_TABLES.items()}
        rec["production_time_s"] = time.perf_counter() - t0
        if not conflicts:  # does the planning step's batch hold a feasible plan? (judge, float32)
            rec["production_batch"] = {}
            for key, run in production.items():
                ok = [v.feasible for v in judge_batch(run.batch_xi, scene, config, dtype="float32")]
                rec["production_batch"][key] = {"rows": len(ok), "feasible_rows": int(sum(ok)),
                                                "safety_feasible": int(sum(ok[r] for r in run.safety_rows))}

    references = None
    if not conflicts:  # the references, from the problems alone (each sample's, then its siblings')
        # (v_min > 0 makes even an obstacle-free problem non-convex: then the multi-start one)
        references = scene_references(xi_star64, scene, config, obstacle_free=obstacle_free and config.problem.v_min == 0,
                                      store=store, max_wall_time_s=max_wall_time_s, max_iter=max_iter)
    for j in range(p_np.shape[0]):
        s: dict[str, Any] = {"index": j, "behaviour": [float(v) for v in p_np[j]]}
        # ---- QP: independent definition, then the shared-matrix cross-check
        ind = solve_qp_independent(p_np[j], np.asarray(scene.ego))
        if ind.success:
            dist = _rel(xi_star[j], ind.xi)
            gap = (qp_cost(np.asarray(xi_star[j], np.float64), p_np[j]) - ind.objective) / max(1.0, ind.objective)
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
            dist = _rel(xi_star[j], ref.xi)
            s[f"qp_{key}"] = {"distance": dist, "time_s": ref.solve_time_s, "status": ref.status}
            if dist > tol.qp_solution:
                rec["failures"].append(f"QP vs {name}: sample {j} distance {dist:.2e} > {tol.qp_solution:.0e}")
        if conflicts:  # nothing to compare the projection with: listed, not judged
            rec["samples"].append(s)
            continue
        reference = references[j]
        s["reference"] = reference.record()
        if reference.solved:
            s["reference_objective"] = reference.objective
        # ---- the solver under test
        if "solver" in tables:
            finite = bool(np.all(np.isfinite(xi_out[j])))
            v = judge(xi_out[j], scene, config, dtype=dtype, xi_star=xi_star64[j])
            obj = v.objective if finite else float("nan")
            s.update(reported_residual=float(reported[j]), finite=finite, objective=obj,
                     judge=_verdict_record(v), converged=v.feasible)
            if reference.solved:
                s["objective_ratio"] = ratio(obj, reference.objective)
                s["distance"] = _rel(xi_out[j], reference.xi) if finite else None
                s["within"] = v.feasible and within_ratio(obj, reference.objective)
                s["better"] = v.feasible and lower_than(obj, reference.objective)
                if obstacle_free:
                    gap = (obj - reference.objective) / max(1.0, reference.objective)
                    s["objective_gap"] = gap
                    if not (gap <= TOL.SOCP_OBJECTIVE_GAP and v.feasible):
                        rec["failures"].append(f"obstacle-free sample {j}: objective gap {gap:.2e}, "
                                               f"violation {v.violation:.2e}, boundary defect {v.equality:.1e}")
            # ---- local optimality: Ipopt warm-started at the answer (never the reference)
            if finite:
                warm = solve_projection_ipopt(xi_star64[j], scene, config, xi0=xi_out[j],
                                              max_wall_time_s=max_wall_time_s, options={"max_iter": int(max_iter)})
                ok, _ = accept(warm.xi, scene, config) if warm.success else (False, None)
                s["ipopt_warm"] = {"verdict": ipopt_verdict(warm) if ok or not warm.success else "inaccurate",
                                   "accepted": ok, "objective": float(warm.objective), "time_s": warm.wall_time_s,
                                   "iterations": warm.iterations, "move": _rel(warm.xi, xi_out[j])}
                if ok and reference.solved:
                    s["ipopt_warm"]["below_reference"] = lower_than(warm.objective, reference.objective)
            else:
                s["ipopt_warm"] = {"verdict": "not_run", "accepted": False}
        # ---- the production projection, at each preset
        if "production" in tables:
            for key, run in production.items():
                pv = judge(run.xi[j], scene, config, dtype="float32", xi_star=xi_star64[j])
                pr: dict[str, Any] = {"judge": _verdict_record(pv), "feasible": pv.feasible, "objective": pv.objective,
                                      "restarted": bool(run.restarted[j]), "clipped": bool(run.clipped[j]),
                                      "anchor_distance": _rel(run.xi_star[j], xi_star64[j])}
                # a clipped input has another anchor than the reference's problem: feasibility is
                # judged (the feasible set is the scene's), the distances to the reference are not formed
                if reference.solved and not run.clipped[j]:
                    pr.update(objective_ratio=ratio(pv.objective, reference.objective),
                              distance=_rel(run.xi[j], reference.xi),
                              within=pv.feasible and within_ratio(pv.objective, reference.objective),
                              better=pv.feasible and lower_than(pv.objective, reference.objective))
                s[key] = pr
        rec["samples"].append(s)
    return rec


# ------------------------------------------------------------------------------ summary
def _name(scene: str, s: dict) -> str:
    return f"{scene}#{s['index']}"


def summarise(records: dict[str, dict], skipped: list[tuple[str, str]] | None = None,
              dtype: str = "float64") -> dict[str, Any]:
    """Statistics and criteria over all samples of all compared scenes.

    ``criteria`` lists {"table", "name", "held", "detail"}; ``failing`` maps scene names (or
    "(all scenes)") to messages; a run passes when ``failing`` is empty.
    """
    skipped = list(skipped or [])
    infeasible = {n: r["infeasible_start"] for n, r in records.items() if r["infeasible_start"]}
    judged = {n: r for n, r in records.items() if not r["infeasible_start"]}
    every = [s for r in records.values() for s in r["samples"]]
    tables = sorted({t for r in records.values() for t in r.get("tables", ())})
    out: dict[str, Any] = {"scenes": len(records), "scenes_judged": len(judged),
                           "samples": sum(len(r["samples"]) for r in judged.values()), "tables": tables,
                           "skipped": [{"scene": n, "error": m} for n, m in skipped],
                           "infeasible_start": [{"scene": n, "conflicts": c} for n, c in infeasible.items()]}
    jax_qp = float(np.median([r["jax_qp_time_s"] for r in records.values()])) if records else None
    for key in ("qp_independent", "qp_osqp", "qp_clarabel"):
        rows = [s[key] for s in every if "distance" in s.get(key, {})]
        t = _stats([x["time_s"] for x in rows])
        out[key] = {"distance": _stats([x["distance"] for x in rows]), "time_s": t, "jax_time_s": jax_qp,
                    "throughput_ratio": t["median"] / jax_qp if t.get("count") and jax_qp else None}
    out["qp_independent"]["objective_gap"] = _stats([s["qp_independent"]["objective_gap"] for s in every
                                                     if "objective_gap" in s.get("qp_independent", {})])

    named = [(n, s, r["obstacle_free"]) for n, r in judged.items() for s in r["samples"]]
    obst = [(n, s) for n, s, free in named if not free]
    free = [(n, s) for n, s, f in named if f]
    with_ref = [(n, s) for n, s in obst if "reference_objective" in s]
    free_ref = [(n, s) for n, s in free if "reference_objective" in s]
    attempts = [a for _, s, _ in named for a in s["reference"]["attempts"]]
    sources = Counter(s["reference"]["source"] for _, s in with_ref)
    coverage = _fraction(len(with_ref), len(obst))
    out["references"] = {
        "obstacle_samples": len(obst), "with_reference": len(with_ref), "coverage": coverage,
        "no_reference": [_name(n, s) for n, s in obst if "reference_objective" not in s],
        "obstacle_free_samples": len(free), "obstacle_free_with_reference": len(free_ref),
        "obstacle_free_no_reference": [_name(n, s) for n, s in free if "reference_objective" not in s],
        "sources": dict(sources.most_common()),
        "from_retry": sum(any(a["accepted"] and a["retry"] for a in s["reference"]["attempts"]) for _, s in with_ref),
        "verdicts": dict(Counter(a["verdict"] for a in attempts)),
        "solves_per_sample": _stats([s["reference"]["solves"] for _, s, _ in named]),
        "accepted_per_sample": _stats([s["reference"]["accepted"] for _, s in with_ref]),
        "time_s": _stats([s["reference"]["time_s"] for _, s, _ in named]),
        "reference_violation": _stats([next((a["violation"] for a in s["reference"]["attempts"]
                                             if a["accepted"] and a["label"] == s["reference"]["source"]), None)
                                       for _, s, _ in named]),
    }
    criteria: list[dict[str, Any]] = []
    if obst:
        criteria.append({"table": "references", "name": "coverage", "held": coverage >= TOL.REFERENCE_COVERAGE,
                         "detail": f"{len(with_ref)} of {len(obst)} obstacle samples ({100 * coverage:.1f} %) have an "
                                   f"independent reference (needs {100 * TOL.REFERENCE_COVERAGE:.0f} %)"})

    if "solver" in tables:
        conv = [(n, s) for n, s in with_ref if s["converged"]]
        passing = [(n, s) for n, s in with_ref if s["within"]]
        warm_judged = [(n, s) for n, s, _ in named if s["converged"] and s["ipopt_warm"].get("accepted")]
        warm_ok = [x for x in warm_judged if x[1]["ipopt_warm"]["move"] <= TOL.IPOPT_WARM_START_MOVE]
        frac = _fraction(len(passing), len(with_ref))
        t_proj = [r["jax_projection_time_s"] for r in judged.values() if "jax_projection_time_s" in r]
        out["solver_table"] = {
            "obstacle_samples_with_reference": len(with_ref),
            "converged": len(conv), "passing": len(passing), "fraction_passing": frac,
            "converged_all_samples": sum(s["converged"] for _, s, _ in named), "samples": len(named),
            "within_given_converged": _fraction(len(passing), len(conv)),
            "objective_ratio": _stats([s["objective_ratio"] for _, s in conv]),
            "objective_gap_percent": _stats([100 * (s["objective_ratio"] - 1) for _, s in conv
                                             if s["objective_ratio"] is not None]),
            "distance": _stats([s["distance"] for _, s in conv]),
            "better": [_name(n, s) for n, s in with_ref if s["better"]],
            "failing": [_name(n, s) for n, s in with_ref if not s["within"]],
            "violation": _stats([s["judge"]["violation"] for _, s, _ in named]),
            "equality": _stats([s["judge"]["equality"] for _, s, _ in named]),
            "reported_residual": _stats([s["reported_residual"] for _, s, _ in named]),
            "warm_judged": len(warm_judged), "warm_ok": len(warm_ok),
            "warm_move_fraction": _fraction(len(warm_ok), len(warm_judged)),
            "warm_move": _stats([s["ipopt_warm"]["move"] for _, s in warm_judged]),
            "warm_below_reference": [_name(n, s) for n, s in with_ref if s["ipopt_warm"].get("below_reference")],
            "warm_verdicts": dict(Counter(s["ipopt_warm"]["verdict"] for _, s, _ in named)),
            "jax_time_s": float(np.median(t_proj)) if t_proj else None,
            "obstacle_free": {
                "samples": len(free), "with_reference": len(free_ref),
                "passing": sum(s["objective_gap"] <= TOL.SOCP_OBJECTIVE_GAP and s["converged"] for _, s in free_ref),
                "objective_gap": _stats([s["objective_gap"] for _, s in free_ref]),
                "distance": _stats([s["distance"] for _, s in free_ref]),
                "violation": _stats([s["judge"]["violation"] for _, s in free]),
            },
        }
        sv = out["solver_table"]
        if obst:
            if not with_ref:
                criteria.append({"table": "solver", "name": "headline", "held": False,
                                 "detail": f"no reference for any of the {len(obst)} obstacle samples"})
            else:
                criteria.append({"table": "solver", "name": "headline", "held": frac >= TOL.IPOPT_PASS_FRACTION,
                                 "detail": f"{len(passing)} of {len(with_ref)} obstacle samples with a reference "
                                           f"({100 * frac:.1f} %) converged (judge, {dtype}) and within "
                                           f"{TOL.IPOPT_OBJECTIVE_RATIO:g} x it (needs "
                                           f"{100 * TOL.IPOPT_PASS_FRACTION:.0f} %)"})
        if warm_judged:
            wf = sv["warm_move_fraction"]
            criteria.append({"table": "solver", "name": "warm_start", "held": wf >= TOL.IPOPT_WARM_START_FRACTION,
                             "detail": f"Ipopt warm-started at {len(warm_judged)} converged answers moved "
                                       f"{len(warm_ok)} ({100 * wf:.1f} %) by <= {TOL.IPOPT_WARM_START_MOVE:g} "
                                       f"(needs {100 * TOL.IPOPT_WARM_START_FRACTION:.0f} %)"})
        if free_ref:
            of = sv["obstacle_free"]
            criteria.append({"table": "solver", "name": "obstacle_free", "held": of["passing"] == len(free_ref),
                             "detail": f"{of['passing']} of {len(free_ref)} obstacle-free samples with a reference "
                                       f"feasible and within {TOL.SOCP_OBJECTIVE_GAP:g} of the SOCP optimum "
                                       "(needs all)"})

    for key, preset in PRODUCTION_TABLES.items() if "production" in tables else ():
        prod = [(n, s, s[key]) for n, s in with_ref]
        feas = [x for x in prod if x[2]["feasible"]]
        within = [x for x in prod if x[2].get("within")]
        pfree = [(n, s, s[key]) for n, s in free_ref]
        batch, iterations = TOL.PRODUCTION_PRESETS[preset]
        out[key] = {
            "preset": preset, "iterations": iterations, "batch": batch,
            "projection_changes": [list(kv) for kv in TOL.PRODUCTION_CHANGES[preset]],
            "obstacle_samples_with_reference": len(prod), "feasible": len(feas), "within": len(within),
            "feasible_fraction": _fraction(len(feas), len(prod)), "within_fraction": _fraction(len(within), len(prod)),
            "objective_ratio": _stats([x[2].get("objective_ratio") for x in feas]),
            "distance": _stats([x[2].get("distance") for x in feas]),
            "violation": _stats([x[2]["judge"]["violation"] for x in prod]),
            "restarted": sum(x[2]["restarted"] for x in prod),
            "clipped": sum(x[2].get("clipped", False) for x in prod),
            "better": [_name(n, s) for n, s, p in prod if p.get("better")],
            "obstacle_free": {"samples": len(pfree), "feasible": sum(p["feasible"] for _, _, p in pfree),
                              "objective_ratio": _stats([p.get("objective_ratio") for _, _, p in pfree if p["feasible"]]),
                              "distance": _stats([p.get("distance") for _, _, p in pfree if p["feasible"]])},
        }
        # the planning step's whole batch, per scene with obstacles: a planner needs one feasible plan
        named_batches = [(n, r["production_batch"][key]) for n, r in judged.items()
                         if not r["obstacle_free"] and key in r.get("production_batch", {})]
        batches = [b for _, b in named_batches]
        out[key]["batches"] = {
            "scenes": len(batches), "with_feasible_plan": sum(b["feasible_rows"] > 0 for b in batches),
            "without_feasible_plan": [n for n, b in named_batches if b["feasible_rows"] == 0],
            "only_safety_feasible": sum(0 < b["feasible_rows"] == b["safety_feasible"] for b in batches),
            "feasible_share": _stats([b["feasible_rows"] / b["rows"] for b in batches])}
        if key == "production":  # both presets' projections, per scene
            out[key]["time_s"] = _stats([r["production_time_s"] for r in judged.values() if "production_time_s" in r])
        pd = out[key]
        if prod:  # a goal of None is no criterion: the figure is printed, not judged
            med = pd["objective_ratio"].get("median")
            goal = TOL.PRODUCTION_FEASIBLE.get(preset)
            if goal is not None:
                criteria.append(
                    {"table": key, "name": "feasible", "held": pd["feasible_fraction"] >= goal,
                     "detail": f"{preset} preset: {len(feas)} of {len(prod)} obstacle samples with a reference "
                               f"({100 * pd['feasible_fraction']:.1f} %) feasible (judge, float32) (goal "
                               f"{100 * goal:.0f} %)"})
            if TOL.PRODUCTION_WITHIN is not None:
                criteria.append(
                    {"table": key, "name": "within", "held": pd["within_fraction"] >= TOL.PRODUCTION_WITHIN,
                     "detail": f"{len(within)} of {len(prod)} ({100 * pd['within_fraction']:.1f} %) feasible and "
                               f"within {TOL.IPOPT_OBJECTIVE_RATIO:g} x the reference (goal "
                               f"{100 * TOL.PRODUCTION_WITHIN:.0f} %)"})
            if TOL.PRODUCTION_RATIO_MEDIAN is not None:
                criteria.append(
                    {"table": key, "name": "ratio",
                     "held": med is not None and med <= TOL.PRODUCTION_RATIO_MEDIAN,
                     "detail": f"median objective ratio of the feasible answers "
                               f"{'n/a' if med is None else f'{med:.3f}'} (goal <= {TOL.PRODUCTION_RATIO_MEDIAN:g})"})
    failing: dict[str, list[str]] = {n: list(r["failures"]) for n, r in records.items() if r["failures"]}
    for c in criteria:
        if not c["held"]:
            failing.setdefault("(all scenes)", []).append(f"{c['table']}: {c['detail']}")
    out["criteria"] = criteria
    out["failing"] = failing
    return out


# ------------------------------------------------------------------------------ printing
def _row(name: str, stats: dict, unit: str = "") -> str:
    if not stats.get("count"):
        return f"  {name:34s} (none)"
    return (f"  {name:34s} median {stats['median']:10.3e}  p95 {stats['p95']:10.3e}  "
            f"max {stats['max']:10.3e} {unit}")


def _names(items: list[str], limit: int = 12) -> str:
    if not items:
        return "none"
    more = f", ... ({len(items) - limit} more)" if len(items) > limit else ""
    return ", ".join(items[:limit]) + more


def _criteria(summary: dict, table: str) -> None:
    for c in summary["criteria"]:
        if c["table"] == table:
            print(f"  [{'held' if c['held'] else 'FAILED'}] {c['detail']}")


def print_summary(summary: dict[str, Any], solver_label: str, dtype: str = "float64") -> None:
    print(f"solver: {solver_label}; scenes compared: {summary['scenes_judged']}, samples: {summary['samples']}; "
          f"infeasible at t = 0: {len(summary['infeasible_start'])}; skipped: {len(summary['skipped'])}")
    for key, title in (("qp_independent", "QP: JAX vs its independent definition (Clarabel)"),
                       ("qp_osqp", "QP: JAX vs OSQP (same matrices)"),
                       ("qp_clarabel", "QP: JAX vs Clarabel (same matrices)")):
        s = summary[key]
        print(title)
        print(_row("solution distance (rel)", s["distance"]))
        if "objective_gap" in s:
            print(_row("objective gap (rel)", s["objective_gap"]))
        print(_row("reference time per QP", s["time_s"], "s"))
    r = summary["references"]
    print("References (independent of the answers judged: Ipopt from starts built from the problem, the best "
          "accepted by the judge; obstacle-free: Clarabel SOCP)")
    cov = "n/a" if r["coverage"] is None else f"{100 * r['coverage']:.1f} %"
    print(f"  obstacle samples with a reference: {r['with_reference']} of {r['obstacle_samples']} ({cov}); "
          f"obstacle-free: {r['obstacle_free_with_reference']} of {r['obstacle_free_samples']}")
    print(f"  no reference: {_names(r['no_reference'] + r['obstacle_free_no_reference'])}")
    if "references_reused" in summary:
        print(f"  stored references reused (judge-accepted): {summary['references_reused']}; "
              f"rejected by the judge and solved again: {summary.get('references_rejected', 0)}")
    print(f"  best start: {r['sources']}; from a retry: {r['from_retry']}")
    print(f"  solve verdicts: {r['verdicts']}")
    print(_row("solves per sample", r["solves_per_sample"]))
    print(_row("accepted solves per sample", r["accepted_per_sample"]))
    print(_row("reference violation (judge)", r["reference_violation"]))
    print(_row("reference time per sample", r["time_s"], "s"))
    _criteria(summary, "references")
    if "solver_table" in summary:
        s = summary["solver_table"]
        n = s["obstacle_samples_with_reference"]
        print(f"Solver table: {solver_label}, {dtype} (converged = feasible by the judge, {dtype} bounds)")
        share = "n/a" if s["fraction_passing"] is None else f"{100 * s['fraction_passing']:.1f} %"
        print(f"  obstacle samples with a reference: {n}; converged {s['converged']}, converged and within "
              f"{TOL.IPOPT_OBJECTIVE_RATIO:g} x the reference {s['passing']} ({share} of {n})")
        print(f"  converged on {s['converged_all_samples']} of all {s['samples']} samples")
        print(_row("objective ratio (converged)", s["objective_ratio"]))
        print(_row("distance to the reference (rel)", s["distance"]))
        print(_row("constraint violation (judge)", s["violation"]))
        print(_row("boundary defect (judge, rel)", s["equality"]))
        print(_row("residual the solver reported", s["reported_residual"]))
        print(f"  better than the reference: {_names(s['better'])}")
        print(f"  not converged or above {TOL.IPOPT_OBJECTIVE_RATIO:g} x: {_names(s['failing'])}")
        of = s["obstacle_free"]
        print(f"  obstacle-free: {of['passing']} of {of['with_reference']} with a reference meet the SOCP criteria")
        print(_row("obstacle-free objective gap (rel)", of["objective_gap"]))
        print(_row("obstacle-free violation (judge)", of["violation"]))
        print(f"  Ipopt warm start at converged answers: verdicts {s['warm_verdicts']}; moved <= "
              f"{TOL.IPOPT_WARM_START_MOVE:g}: {s['warm_ok']} of {s['warm_judged']}")
        print(_row("Ipopt warm-start move (rel)", s["warm_move"]))
        print(f"  warm start below the reference: {_names(s['warm_below_reference'])}")
        if s["jax_time_s"] is not None:
            print(f"  solver time per problem (batched): {s['jax_time_s']:.3e} s")
        _criteria(summary, "solver")
    for key in PRODUCTION_TABLES:
        if key not in summary:
            continue
        pd = summary[key]
        n = pd["obstacle_samples_with_reference"]
        changed = "".join(f", {k} {v:g}" for k, v in pd.get("projection_changes", ()))
        print(f"Production table, {pd['preset']} preset: Planner.project, float32, planner mode, {pd['iterations']} "
              f"iterations{changed}, batch restarts, batches of {pd['batch']} (judged samples + road grid + safety "
              "candidates); feasible = judge, float32 bounds")
        pct = lambda x: "n/a" if x is None else f"{100 * x:.1f} %"  # noqa: E731
        print(f"  obstacle samples with a reference: {n}; feasible {pd['feasible']} ({pct(pd['feasible_fraction'])}), "
              f"feasible and within {TOL.IPOPT_OBJECTIVE_RATIO:g} x {pd['within']} ({pct(pd['within_fraction'])}); "
              f"restarted {pd['restarted']}; inputs clipped to their ranges {pd.get('clipped', 0)} (no ratio or "
              "distance formed)")
        print(_row("objective ratio (feasible)", pd["objective_ratio"]))
        print(_row("distance to the reference (rel)", pd["distance"]))
        print(_row("constraint violation (judge)", pd["violation"]))
        of = pd["obstacle_free"]
        print(f"  obstacle-free: {of['feasible']} of {of['samples']} feasible")
        print(_row("obstacle-free objective ratio", of["objective_ratio"]))
        print(f"  better than the reference: {_names(pd['better'])}")
        bt = pd["batches"]
        print(f"  scenes with obstacles whose batch holds a feasible plan (judge, every row): {bt['with_feasible_plan']} "
              f"of {bt['scenes']}, {bt['only_safety_feasible']} of them only a safety candidate; none: "
              f"{_names(bt['without_feasible_plan'])}")
        print(_row("feasible share of a batch's rows", bt["feasible_share"]))
        if "time_s" in pd:
            print(_row("projection time per scene (both presets)", pd["time_s"], "s"))
        _criteria(summary, key)
    for item in summary["infeasible_start"]:
        print(f"infeasible at t = 0 (not judged): {item['scene']}: "
              + "; ".join(c["message"] for c in item["conflicts"]))
