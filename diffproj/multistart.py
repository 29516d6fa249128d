"""The exact projection of a batch from many starts: ``polish_batch``.

``diffproj.projection.polish.run_polished`` ends each sample at a KKT point near its own ADMM path.
When the anchor xi* drives through a car, that path can end at a stationary point that is
still inside the car's ellipse, or on the worse side of it: a local method (the ADMM, the
SCP polish, Ipopt alike) keeps the side it starts on. The projection problems of one scene
share their feasible set and differ only in the anchor, so two sources of starts come from
the problem alone:

* the siblings: every sample's polished answer (a point of the common feasible set when it
  is feasible), polished again towards each sample's own anchor; SCP from a feasible start
  stays feasible and lowers the objective (``diffproj.projection.polish.polish``);
* a small plan grid: the behavioural QP's outputs for speeds {0, v0 / 2, v0, v_des} (clipped
  to [0, v_max]) and lateral offsets {0, each lane centre} (``start_inputs``), i.e. braking in
  lane, slowing, keeping speed, and moving to each lane.

Each grid trajectory also starts a short ADMM run towards each sample's own anchor (the
ADMM's early, low-penalty iterations move across obstacles that the polish cannot cross).
Every sample is polished from all of them and keeps the best answer by ``best_start`` (its
own residual tier, then the lower objective 1/2 ||xi - xi*||^2); then once more from every
sample's new answer. A sample's answer therefore depends on the other samples of its batch
(that is the point); with B samples and S grid starts the cost is B (1 + 2 B + 2 S) polishes
and B S short ADMM runs besides the B full ones, and the extend stage's B EXTEND_ROWS longer
polishes (``polish_batch``). float64 recommended, as for the polish. The
planners do not call it (planner mode uses ``restarts.restart_states``).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from .behaviour import constant_behaviour
from .projection import ProjectionSolver
from .projection.polish import best_start, polish, polish_tier, run_polished
from .projection.problem import as_floating
from .scene import Scene
from .tolerances import tolerances_for

LANE_WIDTH = 4.0  # m: lane spacing of highway-env and of the built-in suite
LANE_EDGE = 1.0  # m: the lane bounds sit this far outside the outer lane centres
GRID_ITERATIONS = 300  # ADMM iterations from each plan-grid trajectory (stage 2 of polish_batch)
POLISH_STEPS = 16  # SCP steps of each stage 2 and 3 polish (polish_batch), the polish's own default
POLISH_QP_ITERATIONS = 40  # interior-point steps of each SCP step's QP there, the polish's own default
ELASTIC_PENALTY = 1e9  # slack weight of the stage 2 and 3 polishes (polish_batch)
EXTEND_ROWS = 2  # stage-2 answers per sample polished on (polish_batch's extend stage)
EXTEND_STEPS = 48  # more SCP steps of each of them


def lane_offsets(lanes) -> np.ndarray:
    """Lateral offsets (m, ego-relative) of the plan grid for lane bounds ``lanes`` [lower, upper]:
    0 (the current position) and every lane centre, from lower + LANE_EDGE in steps of
    LANE_WIDTH to upper - LANE_EDGE (the middle of a road narrower than that)."""
    lower, upper = (float(v) for v in np.asarray(lanes, np.float64).reshape(2))
    first, last = lower + LANE_EDGE, upper - LANE_EDGE
    if last < first:
        centres = [0.5 * (lower + upper)]
    else:
        centres = list(first + LANE_WIDTH * np.arange(int(np.floor((last - first) / LANE_WIDTH + 1e-9)) + 1))
    offsets = [0.0] + [float(c) for c in centres if abs(c) > 1e-9]
    return np.asarray(offsets)


def start_inputs(scene: Scene, v_max: float, num_segments: int = 4) -> np.ndarray:
    """Behavioural inputs (S, 2m) of the plan grid (module docstring) for ``scene``."""
    ego = np.asarray(scene.ego, np.float64).reshape(4)
    v0 = float(np.hypot(ego[0], ego[1]))
    speeds = sorted({float(np.clip(v, 0.0, v_max)) for v in (0.0, 0.5 * v0, v0, float(np.asarray(scene.v_des)))})
    sv, ov = np.meshgrid(np.asarray(speeds), lane_offsets(scene.lanes), indexing="ij")
    return constant_behaviour(sv.ravel(), ov.ravel(), num_segments)


def grid_starts(solver: ProjectionSolver, scene: Scene, dtype=jnp.float64) -> jax.Array:
    """The plan grid's trajectories (S, 2n): the behavioural QP of ``solver`` at ``start_inputs``."""
    p = start_inputs(scene, float(solver.config.problem.v_max), solver.qp.behaviour_config.num_segments)
    return solver.qp.solve(jnp.asarray(p, dtype), jnp.asarray(np.asarray(scene.ego), dtype))


@functools.lru_cache(maxsize=16)
def _own(solver: ProjectionSolver, iterations: int | None):
    return jax.jit(jax.vmap(lambda x, scene: run_polished(solver, x, scene, iterations=iterations)[0],
                            in_axes=(0, None)))


@functools.lru_cache(maxsize=16)
def _admm_pairs(solver: ProjectionSolver, iterations: int):
    """ADMM for every (anchor b, start s) pair: anchors (B, 2n), starts (S, 2n) -> (B, S, 2n)."""
    def run(xi_star, scene, starts):
        b, s = xi_star.shape[0], starts.shape[0]
        one = lambda x, x0: solver.run(x, scene, xi0=x0, iterations=iterations).xi  # noqa: E731
        out = jax.vmap(one)(jnp.repeat(xi_star, s, axis=0), jnp.tile(starts, (b, 1)))
        return out.reshape(b, s, -1)

    return jax.jit(run)


@functools.lru_cache(maxsize=16)
def _polish_rows(solver: ProjectionSolver, elastic_penalty: float, steps: int, qp_iterations: int):
    return jax.jit(jax.vmap(lambda x, scene, s: polish(solver, x, scene, s, elastic_penalty=elastic_penalty,
                                                       steps=steps, qp_iterations=qp_iterations),
                            in_axes=(0, None, 0)))


@functools.lru_cache(maxsize=16)
def _polish_each(solver: ProjectionSolver, elastic_penalty: float, steps: int, qp_iterations: int):
    """Like ``_polish_rows`` but every row's own result: starts (B, m, 2n) -> fields (B, m, ...)."""
    one = lambda x, scene, c: polish(solver, x, scene, c, elastic_penalty=elastic_penalty,  # noqa: E731
                                     steps=steps, qp_iterations=qp_iterations)
    return jax.jit(jax.vmap(jax.vmap(one, in_axes=(None, None, 0)), in_axes=(0, None, 0)))


def _best_rows(results, tol: float, *, relabel: bool = True):
    """Each sample's best row (``best_start``) of results with fields (B, m, ...), ``start`` set
    to that row (what ``_polish_rows`` returns, from results that keep every row), or with
    ``relabel=False`` left as the row's own."""
    index = jax.vmap(lambda r: best_start(r, tol))(results)
    rows = jnp.arange(index.shape[0])
    best = jax.tree_util.tree_map(lambda a: a[rows, index], results)
    return best._replace(start=index) if relabel else best


def polish_batch(solver: ProjectionSolver, xi_star, scene: Scene, *, iterations: int | None = None,
                 grid: bool = True, siblings: bool = True, grid_iterations: int = GRID_ITERATIONS,
                 elastic_penalty: float = ELASTIC_PENALTY, polish_steps: int = POLISH_STEPS,
                 qp_iterations: int = POLISH_QP_ITERATIONS, extend_rows: int = EXTEND_ROWS,
                 extend_steps: int = EXTEND_STEPS):
    """Project anchors xi* (B, 2n) in one scene exactly (module docstring):

    1. ``run_polished`` per sample (ADMM for ``iterations``, default ``config.admm.iterations``,
       then polish from its own iterates);
    2. each sample polished from: its answer of 1, the siblings' answers of 1, the plan grid's
       trajectories, and the ADMM run ``grid_iterations`` from each grid trajectory towards its
       own anchor (``grid=False`` or ``siblings=False`` leaves those sources out);
    3. with siblings, each sample polished once more from every sample's answer of 2 (an
       answer found for one anchor is a start for all).

    With ``extend_rows`` k > 0, stage 2 also keeps each row's own answer, and each sample's k
    answers of the lowest objective within the tolerance (``polish_tier`` <= 1) are polished on
    for ``extend_steps`` more SCP steps, the better of that and the stage's answer kept
    (``best_start``): an answer still moving towards a better optimum after ``polish_steps``
    can rank below a converged worse one (docs/convergence.md). 0 turns the extend stage off.

    Polishes of 2 and 3 use ``elastic_penalty`` (the exact-penalty weight of the convex
    subproblems' slack; it must exceed their multipliers, which reach 1e6 in the dense suite
    scenes, where 1e6 left violations of 1e-3 m that 1e9 removes) and ``polish_steps`` SCP
    steps of ``qp_iterations`` interior-point steps each. On four-lane snapshots from driving
    16 SCP steps can stop well above a local optimum that more steps reach; the extend stage
    at its defaults (2 rows x 48 more steps) brings them there at about 1.1x the time of the
    batch without it (docs/convergence.md: measured counts on both driving sets). Returns a
    ``PolishResult`` with a leading batch axis (``start``: the row of the last polish it came
    from). Eager; each stage is jitted and cached."""
    for key, value, least in (("polish_steps", polish_steps, 1), ("qp_iterations", qp_iterations, 1),
                              ("extend_rows", extend_rows, 0), ("extend_steps", extend_steps, 1)):
        if not isinstance(value, int) or isinstance(value, bool) or value < least:
            raise ValueError(f"polish_batch: {key} must be an integer >= {least}, got {value!r}")
    xi_star = as_floating(xi_star)
    if xi_star.ndim != 2:
        raise ValueError(f"polish_batch: xi_star must have shape (B, 2n), got {xi_star.shape}")
    dtype = xi_star.dtype
    scene = scene.astype(dtype)
    batch = xi_star.shape[0]
    first = _own(solver, iterations)(xi_star, scene)
    rows = [first.xi[:, None]]
    if siblings:
        rows.append(jnp.broadcast_to(first.xi[None], (batch,) + first.xi.shape))
    if grid:
        plans = grid_starts(solver, scene, dtype)
        rows.append(jnp.broadcast_to(plans[None], (batch,) + plans.shape))
        rows.append(_admm_pairs(solver, int(grid_iterations))(xi_star, scene, plans))
    if len(rows) == 1:
        return first
    polish = _polish_rows(solver, float(elastic_penalty), polish_steps, qp_iterations)
    starts = jnp.concatenate(rows, axis=1)
    if extend_rows:
        tol = tolerances_for(dtype).projection_residual
        each = _polish_each(solver, float(elastic_penalty), polish_steps, qp_iterations)(xi_star, scene, starts)
        out = _best_rows(each, tol)
        score = jnp.where(polish_tier(each.residual.total, tol) <= 1, each.objective, jnp.inf)
        pick = jnp.argsort(score, axis=1)[:, :extend_rows]  # (B, k) rows of starts
        longer = jnp.take_along_axis(each.xi, pick[:, :, None], axis=1)
        ext = _polish_rows(solver, float(elastic_penalty), extend_steps, qp_iterations)(xi_star, scene, longer)
        ext = ext._replace(start=jnp.take_along_axis(pick, ext.start[:, None], axis=1)[:, 0])
        both = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, jnp.asarray(b, a.dtype)], axis=1), out, ext)
        out = _best_rows(both, tol, relabel=False)  # each keeps the row of starts it came from
    else:
        out = polish(xi_star, scene, starts)
    if siblings:
        again = jnp.concatenate([out.xi[:, None], jnp.broadcast_to(out.xi[None], (batch,) + out.xi.shape)], axis=1)
        out = polish(xi_star, scene, again)
    return out
