"""One planning step: behavioural inputs -> (clip) -> QP -> projection -> selection.

``Planner.plan`` is the validated API boundary (clear errors for bad shapes, NaN/inf,
infeasible scenes); ``plan_step`` is the pure, jit/vmap/grad-able function beneath it.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .basis import evaluate_axes, make_basis
from .behaviour import clip_behaviour
from .config import PlannerConfig
from .feasibility import check_feasible
from .projection import ProjectionSolver, Residuals, project_batch
from .qp import BehaviouralQP
from .restarts import restart_states
from .safety import safety_rows
from .scene import Scene, validate_scene
from .selection import Selection, select


class PlanResult(NamedTuple):
    """Everything a planning step computed, batched over the B behavioural inputs."""

    xi_star: jax.Array  # (B, 2n) QP solutions (projection anchors)
    xi: jax.Array  # (B, 2n) projected
    lam: jax.Array  # (B, 2n) final multipliers (warm start for the next step)
    history: Residuals  # fields (B, N + 1)
    selection: Selection
    restarted: jax.Array | None = None  # (B,) bool: continued from a donor (diffproj/restarts.py)

    @property
    def residual(self) -> Residuals:
        return Residuals(*(h[..., -1] for h in self.history))

    @property
    def chosen(self) -> jax.Array:
        return self.xi[self.selection.index]


def positions(xi, basis_config=None):
    """(..., num, 2) sampled (x, y) of coefficients xi (..., 2n)."""
    from .config import BasisConfig

    basis = make_basis(basis_config or BasisConfig())
    xi = jnp.asarray(xi)
    return jnp.stack(evaluate_axes(xi, jnp.asarray(basis.W, xi.dtype)), axis=-1)


class Planner(eqx.Module):
    config: PlannerConfig = eqx.field(static=True, default=PlannerConfig())

    @property
    def qp(self) -> BehaviouralQP:
        return BehaviouralQP(self.config.basis, self.config.behaviour)

    @property
    def solver(self) -> ProjectionSolver:
        return ProjectionSolver(self.config.projection, self.config.basis, self.config.behaviour)

    def plan_step(self, scene: Scene, behaviours, *, lam0=None, iterations: int | None = None,
                  clip: bool = False, last_anchor=None, safety=None) -> PlanResult:
        """Pure planning step for behaviours (B, 2m); dtype follows ``behaviours``.

        ``clip`` first clips the inputs to their ranges (``behaviour.clip_behaviour``: speeds
        to [0, v_max], offsets to the lanes). ``last_anchor`` (2n,) and ``safety`` (S, 2m)
        place the warm start and the safety candidates (``place_rows``).
        """
        behaviours = jnp.asarray(behaviours)
        scene = scene.astype(behaviours.dtype)
        xi_star = self.behaviour_anchors(scene, behaviours, clip=clip)
        return self.plan_anchors(scene, xi_star, lam0=lam0, iterations=iterations, last_anchor=last_anchor,
                                 safety=safety)

    def place_rows(self, scene: Scene, xi_star, *, lam0=None, last_anchor=None, safety=None):
        """(xi_star, lam0) with the fixed rows of a planning step's batch in place; the rows
        they replace are the sampler's last ones, and their multipliers start from zero.

        ``last_anchor`` (2n,), the previous plan shifted (a warm start), replaces row B - 1.
        ``safety`` (S, 2m), the safety candidates' behavioural inputs (``safety.
        safety_behaviours``), replace rows B - 1 - S .. B - 2 with their QP anchors; they are
        left out when the batch has fewer than S + 2 rows."""
        xi_star = jnp.asarray(xi_star)
        batch = xi_star.shape[0]
        rows = []
        if last_anchor is not None:
            xi_star = xi_star.at[-1].set(jnp.asarray(last_anchor, xi_star.dtype))
            rows.append(batch - 1)
        placed = safety_rows(batch, jnp.shape(safety)[0]) if safety is not None else range(0)
        if placed:
            anchors = self.behaviour_anchors(scene, jnp.asarray(safety, xi_star.dtype), clip=True)
            xi_star = xi_star.at[placed.start:placed.stop].set(anchors)
            rows.extend(placed)
        if lam0 is not None and rows:
            lam0 = jnp.asarray(lam0).at[jnp.asarray(rows)].set(0.0)
        return xi_star, lam0

    def behaviour_anchors(self, scene: Scene, behaviours, *, clip: bool = False):
        """QP anchors xi* (B, 2n) of behaviours (B, 2m), first clipped to their ranges when
        ``clip``; dtype follows ``behaviours``."""
        behaviours = jnp.asarray(behaviours)
        scene = scene.astype(behaviours.dtype)
        if clip:
            behaviours = clip_behaviour(behaviours, scene.lanes, self.config.projection.problem.v_max,
                                        self.config.behaviour.num_segments)
        return self.qp.solve(behaviours, scene.ego)

    def plan_anchors(self, scene: Scene, xi_star, *, lam0=None, xi0=None,
                     iterations: int | None = None, last_anchor=None, safety=None) -> PlanResult:
        """Project anchors xi* (B, 2n) that came from any source (the behavioural QP, a
        goal QP, a shifted previous plan), with the warm start and safety rows in place
        (``place_rows``), and select one. Pure; dtype follows ``xi_star``."""
        xi_star = jnp.asarray(xi_star)
        scene = scene.astype(xi_star.dtype)
        xi_star, lam0 = self.place_rows(scene, xi_star, lam0=lam0, last_anchor=last_anchor, safety=safety)
        state, restarted = self.project(scene, xi_star, lam0=lam0, xi0=xi0, iterations=iterations)
        sel = select(state.xi, state.history.total[..., -1], scene.v_des, self.config.selection,
                     self.config.basis, scene)
        return PlanResult(xi_star=xi_star, xi=state.xi, lam=state.lam, history=state.history,
                          selection=sel, restarted=restarted)

    def project(self, scene: Scene, xi_star, *, lam0=None, xi0=None, iterations: int | None = None):
        """(ProjectionState, restarted (B,) bool): ``project_batch`` with the batch restarts of
        ``config.restart`` (diffproj/restarts.py). The run is split at ``restart.at`` of its
        iterations; the penalty ramp spans the whole run, as without restarts. With history,
        entry k is the violation of iterate k of the sample's path, restart included."""
        solver = self.solver
        total = solver.config.admm.iterations if iterations is None else int(iterations)
        first = int(round(self.config.restart.at * total))
        batch = xi_star.shape[0]
        if first < 1 or first >= total or batch < 2:
            state = project_batch(solver, xi_star, scene, lam0=lam0, xi0=xi0, iterations=total)
            return state, jnp.zeros(batch, bool)
        head = project_batch(solver, xi_star, scene, lam0=lam0, xi0=xi0, iterations=first, ramp=total)
        resumed, restarted = restart_states(head.state, head.history.total[:, -1], xi_star, self.config.restart)
        # the iteration count and the ramp are shared by the batch (scalars: project_batch)
        count = functools.partial(jnp.asarray, dtype=jnp.int32)
        resumed = resumed._replace(iteration=count(first), ramp=count(total))
        tail = project_batch(solver, xi_star, scene, iterations=total - first, state=resumed)
        if solver.config.execution.history:
            tail = tail._replace(history=Residuals(*(jnp.concatenate([h[:, :-1], t], axis=1)
                                                     for h, t in zip(head.history, tail.history))))
        return tail, restarted

    def validate_inputs(self, scene: Scene, behaviours, *, lam0=None, name: str = "scene",
                        require_feasible: bool = True) -> None:
        """Raise ValueError (SceneError / InfeasibleSceneError) naming the problem."""
        validate_scene(scene, name=name, max_obstacles=self.config.projection.problem.max_obstacles)
        if require_feasible:
            check_feasible(scene, self.config.projection, name=name)
        p = np.asarray(behaviours)
        m = self.config.behaviour.num_inputs
        if p.ndim != 2 or p.shape[1] != m or p.shape[0] < 1:
            raise ValueError(f"behaviours must have shape (B, {m}) with B >= 1, got {p.shape}")
        if not np.all(np.isfinite(p)):
            raise ValueError("behaviours contain NaN or inf")
        if lam0 is not None:
            lam = np.asarray(lam0)
            n2 = 2 * self.config.basis.num_coefficients
            if lam.shape != (p.shape[0], n2):
                raise ValueError(f"lam0 must have shape ({p.shape[0]}, {n2}), got {lam.shape}")
            if not np.all(np.isfinite(lam)):
                raise ValueError("lam0 contains NaN or inf")

    def plan(self, scene: Scene, behaviours, *, lam0=None, name: str = "scene",
             require_feasible: bool = True, iterations: int | None = None) -> PlanResult:
        """Validated, jit-compiled planning step (compiled once per shape and dtype)."""
        self.validate_inputs(scene, behaviours, lam0=lam0, name=name, require_feasible=require_feasible)
        result = _plan_jit(self, scene, jnp.asarray(behaviours), lam0, iterations)
        if not bool(jnp.all(jnp.isfinite(result.xi))):  # guard: never hand out a NaN plan
            raise FloatingPointError(f"scene {name!r}: the projection produced non-finite values")
        return result


@eqx.filter_jit
def _plan_jit(planner: Planner, scene: Scene, behaviours, lam0, iterations):
    return planner.plan_step(scene, behaviours, lam0=lam0, iterations=iterations)
