"""The projection optimizer: the one implementation shared by every planner and by training.

Solves, for one problem (``jax.vmap`` it, or use ``project_batch``),

    minimize 1/2 ||xi - xi*||^2   s.t.  A xi = b,  collision ellipses,  speed and
                                        acceleration norm bounds,  lane bounds

in the paper's reformulation ``F xi = e, e in C`` (F = [W; Wd; Wdd] per constraint block,
C the product of the constraint sets, whose projections are closed form: constraints.py)
by **scaled ADMM** with fixed penalties rho:

    e_k      = Pi_C(F xi_k + u_{k-1})
    u_k      = u_{k-1} + F xi_k - e_k
    xi_{k+1} = argmin w/2 ||xi - xi*||^2 + 1/2 ||F xi - e_k + u_k||^2_rho   s.t. A xi = b

The paper's iteration keeps its multiplier only in coefficient space and projects F xi
itself; then every feasible xi is a fixed point, and the answer can be far from the
closest feasible trajectory (measured: cost 6x to 1100x Ipopt's; docs/convergence.md).
With the dual u in constraint space, fixed points are KKT points of the projection.

The xi-step's KKT matrix depends only on the configuration and the number of active
obstacles, so its inverse is computed once, in float64 with refinement, for every count
0..K, and applied in *correction form* ``xi_{k+1} = xi_k + M (g_k; b - A xi_k)`` with
``g_k = w (xi* - xi_k) + F^T rho (u_{k-1} - 2 u_k)``, so float32 only multiplies small
quantities. Obstacle sums are taken before the product with W. The coefficient-space
multiplier ``lam = -F^T rho u`` (2n,) is returned and accepted as a warm start (lifted to
duals by a least-squares map), as the learned planners need; ``dual`` is the exact state.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._linalg import kkt_matrix, refined_solve
from .basis import make_basis
from .config import BasisConfig, BehaviourConfig, ProjectionConfig
from .constraints import (
    acceleration_residual,
    lane_residual,
    obstacle_residual,
    safe_norm,
    velocity_residual,
)
from .qp import BehaviouralQP, qp_matrices
from .scene import Scene


class Residuals(NamedTuple):
    """2-norms of the constraint residuals per type (any common shape, e.g. (N + 1,))."""

    obstacle: jax.Array
    velocity: jax.Array
    acceleration: jax.Array
    lane: jax.Array

    @property
    def total(self) -> jax.Array:
        """c_res = ||r_obs|| + ||r_vel|| + ||r_acc|| + ||r_lane|| (plain, unsquared)."""
        return self.obstacle + self.velocity + self.acceleration + self.lane


class ProjectionState(NamedTuple):
    """Result of a run.

    xi: (2n,) coefficients [c_x, c_y] of the returned iterate;
    lam: (2n,) coefficient-space multipliers -F^T rho u (warm start for a next run);
    history: Residuals with fields (N + 1,): entry k is the constraint violation
      ||F xi_k - Pi_C(F xi_k)|| of iterate k per constraint type (0 = the start, e.g. the QP
      output; N = the returned xi);
    dual: the ADMM duals (exact warm start).
    """

    xi: jax.Array
    lam: jax.Array
    history: Residuals
    dual: "Duals"

    @property
    def iterations(self) -> int:
        return self.history.obstacle.shape[-1] - 1

    @property
    def residual(self) -> Residuals:
        """Constraint violation of the returned iterate."""
        return Residuals(*(h[..., -1] for h in self.history))


class ProjectionMatrices(NamedTuple):
    """float64 constants: F = [W; Wd; Wdd] and per-obstacle-count KKT inverse blocks."""

    F: np.ndarray  # (3 num, n)
    A_x: np.ndarray  # (mx, n)
    A_y: np.ndarray  # (my, n)
    Mx: np.ndarray  # (K + 1, n, n)    x block acting on the gradient-like term
    Mx_eq: np.ndarray  # (K + 1, n, mx) x block acting on the equality defect
    My: np.ndarray
    My_eq: np.ndarray
    lift_x: np.ndarray  # (K + 1, n, n) pinv(F^T rho F), multipliers -> duals
    lift_y: np.ndarray
    t: np.ndarray  # (num,)


@functools.lru_cache(maxsize=32)
def projection_matrices(basis_config: BasisConfig, behaviour_config: BehaviourConfig,
                        config: ProjectionConfig) -> ProjectionMatrices:
    basis = make_basis(basis_config)
    qpm = qp_matrices(basis_config, behaviour_config)
    n = basis.num_coefficients
    A_x = qpm.A[: qpm.num_eq_x, :n]
    A_y = qpm.A[qpm.num_eq_x:, n:]
    W, Wd, Wdd = basis.W, basis.Wd, basis.Wdd
    base = (config.rho_anchor * np.eye(n) + config.rho_velocity * Wd.T @ Wd
            + config.rho_acceleration * Wdd.T @ Wdd)
    lane = 2.0 * config.rho_lane * W.T @ W  # G^T G with G = [W; -W]
    out = {"x": ([], [], []), "y": ([], [], [])}
    for count in range(config.max_obstacles + 1):
        H_obs = base + count * config.rho_obstacle * W.T @ W
        for axis, H, A in (("x", H_obs, A_x), ("y", H_obs + lane, A_y)):
            me = A.shape[0]
            X = refined_solve(kkt_matrix(H, A), np.eye(n + me))
            out[axis][0].append(X[:n, :n])
            out[axis][1].append(X[:n, n:])
            out[axis][2].append(np.linalg.pinv(H - config.rho_anchor * np.eye(n), rcond=1e-12))
    mats = ProjectionMatrices(
        F=basis.stacked, A_x=A_x, A_y=A_y,
        Mx=np.stack(out["x"][0]), Mx_eq=np.stack(out["x"][1]),
        My=np.stack(out["y"][0]), My_eq=np.stack(out["y"][1]),
        lift_x=np.stack(out["x"][2]), lift_y=np.stack(out["y"][2]), t=basis.t,
    )
    for a in mats:
        a.setflags(write=False)
    return mats


class Duals(NamedTuple):
    """Scaled ADMM duals, one per constraint row (units of the row: m, m/s, m/s^2).

    obstacle_x, obstacle_y (K, num): per obstacle slot; velocity_x/_y, acceleration_x/_y
    (num,); lane_upper (num,) for y <= upper, lane_lower (num,) for -y <= -lower.
    Kept as separate arrays: stacking them made XLA copy and transpose every iteration.
    """

    obstacle_x: jax.Array
    obstacle_y: jax.Array
    velocity_x: jax.Array
    velocity_y: jax.Array
    acceleration_x: jax.Array
    acceleration_y: jax.Array
    lane_upper: jax.Array
    lane_lower: jax.Array


class _Problem(NamedTuple):
    """Per-problem data cast to the working dtype (built once, outside the loop)."""

    anchor: jax.Array  # (2, n)
    b_x: jax.Array
    b_y: jax.Array
    obs_x: jax.Array  # (K, num) predicted centres
    obs_y: jax.Array
    mask: jax.Array  # (K, 1)
    lanes: jax.Array  # (2,)
    Mx: jax.Array
    Mx_eq: jax.Array
    My: jax.Array
    My_eq: jax.Array
    lift_x: jax.Array  # (n, n) pinv(F^T rho F) for the x axis
    lift_y: jax.Array


class ProjectionSolver(eqx.Module):
    """Hyperparameters of the projection; all numerics are pure functions of these.

    Use ``run`` for one problem and ``jax.vmap`` (or ``project_batch``) for many. Inputs
    keep their dtype (float32 or float64); jit, vmap and grad compose.
    """

    config: ProjectionConfig = eqx.field(static=True, default=ProjectionConfig())
    basis_config: BasisConfig = eqx.field(static=True, default=BasisConfig())
    behaviour_config: BehaviourConfig = eqx.field(static=True, default=BehaviourConfig())

    @property
    def matrices(self) -> ProjectionMatrices:
        return projection_matrices(self.basis_config, self.behaviour_config, self.config)

    @property
    def qp(self) -> BehaviouralQP:
        return BehaviouralQP(self.basis_config, self.behaviour_config)

    @property
    def num_coefficients(self) -> int:
        return self.basis_config.num_coefficients

    # ---------------------------------------------------------------- problem set-up
    def _problem(self, xi_star, scene: Scene) -> _Problem:
        dtype = xi_star.dtype
        mats = self.matrices
        n = self.num_coefficients
        scene = scene.astype(dtype)
        b = self.qp.rhs(scene.ego)
        t = jnp.asarray(mats.t, dtype)
        obs = scene.obstacles
        obs_x = obs[:, 0:1] + obs[:, 2:3] * t[None, :]
        obs_y = obs[:, 1:2] + obs[:, 3:4] * t[None, :]
        count = jnp.clip(jnp.round(jnp.sum(scene.mask)).astype(jnp.int32), 0, self.config.max_obstacles)
        cast = functools.partial(jnp.asarray, dtype=dtype)
        mx = mats.A_x.shape[0]
        return _Problem(
            anchor=xi_star.reshape(2, n), b_x=b[:mx], b_y=b[mx:], obs_x=obs_x, obs_y=obs_y,
            mask=scene.mask[:, None], lanes=scene.lanes,
            Mx=cast(mats.Mx)[count], Mx_eq=cast(mats.Mx_eq)[count],
            My=cast(mats.My)[count], My_eq=cast(mats.My_eq)[count],
            lift_x=cast(mats.lift_x)[count], lift_y=cast(mats.lift_y)[count],
        )

    def _blocks(self, c):
        F = jnp.asarray(self.matrices.F, c.dtype)
        num = F.shape[0] // 3
        Z = c @ F.T  # (2, 3 num): [pos, vel, acc] for x and y
        return F, num, Z[:, :num], Z[:, num:2 * num], Z[:, 2 * num:]

    def _violation(self, pos, vel, acc, prob: _Problem) -> Residuals:
        """Norms of F xi - Pi_C(F xi) per constraint type: the constraint violation."""
        cfg = self.config
        rox, roy = obstacle_residual(pos[0], pos[1], prob.obs_x, prob.obs_y, cfg.ellipse_a, cfg.ellipse_b)
        rvx, rvy = velocity_residual(vel[0], vel[1], cfg.v_min, cfg.v_max)
        rax, ray = acceleration_residual(acc[0], acc[1], cfg.a_max)
        above, below = lane_residual(pos[1], prob.lanes[0], prob.lanes[1])
        return Residuals(
            obstacle=safe_norm(jnp.sum(prob.mask * (rox * rox + roy * roy))),
            velocity=safe_norm(jnp.sum(rvx * rvx + rvy * rvy)),
            acceleration=safe_norm(jnp.sum(rax * rax + ray * ray)),
            lane=safe_norm(jnp.sum(above * above + below * below)),
        )

    def _step(self, prob: _Problem, carry, _):
        c, u = carry
        cfg = self.config
        F, num, pos, vel, acc = self._blocks(c)
        x, y = pos[0], pos[1]
        norms = self._violation(pos, vel, acc, prob)
        # e = Pi_C(F xi + u); the new dual q = (F xi + u) - e is the shifted point's residual
        qox, qoy = obstacle_residual(x + u.obstacle_x, y + u.obstacle_y,
                                     prob.obs_x, prob.obs_y, cfg.ellipse_a, cfg.ellipse_b)
        qox = qox * prob.mask
        qoy = qoy * prob.mask
        qvx, qvy = velocity_residual(vel[0] + u.velocity_x, vel[1] + u.velocity_y, cfg.v_min, cfg.v_max)
        qax, qay = acceleration_residual(acc[0] + u.acceleration_x, acc[1] + u.acceleration_y, cfg.a_max)
        q_up = jnp.maximum(y + u.lane_upper - prob.lanes[1], 0.0)
        q_low = jnp.maximum(u.lane_lower - y + prob.lanes[0], 0.0)
        q = Duals(qox, qoy, qvx, qvy, qax, qay, q_up, q_low)
        # F^T rho (u - 2 q): the xi-step's right-hand side in correction form
        px = cfg.rho_obstacle * jnp.sum(u.obstacle_x - 2.0 * qox, axis=0)
        py = (cfg.rho_obstacle * jnp.sum(u.obstacle_y - 2.0 * qoy, axis=0)
              + cfg.rho_lane * ((u.lane_upper - 2.0 * q_up) - (u.lane_lower - 2.0 * q_low)))
        vx = cfg.rho_velocity * (u.velocity_x - 2.0 * qvx)
        vy = cfg.rho_velocity * (u.velocity_y - 2.0 * qvy)
        ax = cfg.rho_acceleration * (u.acceleration_x - 2.0 * qax)
        ay = cfg.rho_acceleration * (u.acceleration_y - 2.0 * qay)
        W, Wd, Wdd = F[:num], F[num:2 * num], F[2 * num:]
        Tx = px @ W + vx @ Wd + ax @ Wdd
        Ty = py @ W + vy @ Wd + ay @ Wdd
        A_x = jnp.asarray(self.matrices.A_x, c.dtype)
        A_y = jnp.asarray(self.matrices.A_y, c.dtype)
        w = cfg.rho_anchor
        dx = prob.Mx @ (w * (prob.anchor[0] - c[0]) + Tx) + prob.Mx_eq @ (prob.b_x - A_x @ c[0])
        dy = prob.My @ (w * (prob.anchor[1] - c[1]) + Ty) + prob.My_eq @ (prob.b_y - A_y @ c[1])
        return (c + jnp.stack([dx, dy]), q), norms

    def _run_schedule(self, xi_star, scene, lam0, xi0, num_iter, dual0) -> ProjectionState:
        """rho continuation: each factor of ``rho_schedule`` for an equal share of the
        iterations, carrying xi and the duals (rescaled: scaled duals are y / rho) across
        levels. Every level's matrices are pre-factored like the fixed-rho ones. Measured
        on 56 suite problems, 2000 iterations, schedule (0.1, 0.3, 1, 3, 10) x 100: 57 %
        converged and within 5 % of Ipopt, against 38 % with rho fixed at 100."""
        levels = self.config.rho_schedule
        shares = [num_iter // len(levels)] * len(levels)
        shares[-1] += num_iter - sum(shares)
        state, histories, prev = None, [], None
        xi, dual = xi0, dual0
        for k, (factor, count) in enumerate(zip(levels, shares)):
            if state is not None:
                xi = state.xi
                dual = Duals(*(d * (prev / factor) for d in state.dual))
            sub = _level_solver(self, factor, count)
            state = sub.run(xi_star, scene, lam0 if k == 0 else None, xi, count, dual)
            histories.append(state.history if k == 0 else Residuals(*(h[1:] for h in state.history)))
            prev = factor
        history = Residuals(*(jnp.concatenate(parts) for parts in zip(*histories)))
        return state._replace(history=history)

    # ---------------------------------------------------------------- multipliers
    def zero_duals(self, dtype=jnp.float32) -> Duals:
        K, num = self.config.max_obstacles, self.basis_config.num_samples
        return Duals(jnp.zeros((K, num), dtype), jnp.zeros((K, num), dtype),
                     *(jnp.zeros(num, dtype) for _ in range(6)))

    def _coefficient_multiplier(self, u: Duals, prob: _Problem, dtype) -> jax.Array:
        """lam = -F^T rho u (2, n): the duals' net pull in coefficient space."""
        cfg = self.config
        F = jnp.asarray(self.matrices.F, dtype)
        num = F.shape[0] // 3
        W, Wd, Wdd = F[:num], F[num:2 * num], F[2 * num:]
        px = cfg.rho_obstacle * jnp.sum(u.obstacle_x * prob.mask, axis=0)
        py = cfg.rho_obstacle * jnp.sum(u.obstacle_y * prob.mask, axis=0) + cfg.rho_lane * (u.lane_upper - u.lane_lower)
        lx = px @ W + cfg.rho_velocity * u.velocity_x @ Wd + cfg.rho_acceleration * u.acceleration_x @ Wdd
        ly = py @ W + cfg.rho_velocity * u.velocity_y @ Wd + cfg.rho_acceleration * u.acceleration_y @ Wdd
        return -jnp.stack([lx, ly])

    def _lift(self, lam, prob: _Problem, dtype) -> Duals:
        """Duals u = -F pinv(F^T rho F) lam, so that -F^T rho u = lam (least-squares lift)."""
        F = jnp.asarray(self.matrices.F, dtype)
        num = F.shape[0] // 3
        d = jnp.stack([prob.lift_x @ lam[0], prob.lift_y @ lam[1]])  # (2, n)
        pos, vel, acc = -d @ F[:num].T, -d @ F[num:2 * num].T, -d @ F[2 * num:].T
        K = self.config.max_obstacles
        ox = jnp.broadcast_to(pos[0][None], (K, num)) * prob.mask
        oy = jnp.broadcast_to(pos[1][None], (K, num)) * prob.mask
        return Duals(ox, oy, vel[0], vel[1], acc[0], acc[1], pos[1], -pos[1])

    # ---------------------------------------------------------------- public API
    def residuals(self, xi, scene: Scene) -> Residuals:
        """Constraint violation norms of coefficients xi (2n,) in a scene (no iteration)."""
        xi = jnp.asarray(xi)
        prob = self._problem(xi, scene)
        _, _, pos, vel, acc = self._blocks(xi.reshape(2, -1))
        return self._violation(pos, vel, acc, prob)

    def run(self, xi_star, scene: Scene, lam0=None, xi0=None, iterations: int | None = None,
            dual0: Duals | None = None) -> ProjectionState:
        """Project anchor xi* (2n,) in ``scene``.

        Warm starts: ``xi0`` (2n,) initial iterate (default xi*); ``dual0`` exact duals from
        a previous state; or ``lam0`` (2n,) coefficient-space multipliers, lifted to duals.
        ``iterations`` overrides the config (it is static: a new value recompiles).
        """
        xi_star = jnp.asarray(xi_star)
        if not jnp.issubdtype(xi_star.dtype, jnp.floating):
            xi_star = xi_star.astype(jnp.result_type(float))
        dtype = xi_star.dtype
        n = self.num_coefficients
        num_iter = self.config.iterations if iterations is None else int(iterations)
        if self.config.rho_schedule:
            return self._run_schedule(xi_star, scene, lam0, xi0, num_iter, dual0)
        prob = self._problem(xi_star, scene)
        c0 = prob.anchor if xi0 is None else jnp.asarray(xi0, dtype).reshape(2, n)
        if dual0 is not None:
            u0 = Duals(*(jnp.asarray(a, dtype) for a in dual0))
        elif lam0 is not None:
            u0 = self._lift(jnp.asarray(lam0, dtype).reshape(2, n), prob, dtype)
        else:
            # derived from c0 (not fresh constants) so that the carry has the same type as
            # the scan's output under shard_map, where the batch axis is "varying"
            u0 = jax.tree_util.tree_map(lambda a: a + jnp.zeros_like(c0[0, 0]), self.zero_duals(dtype))
        step = functools.partial(self._step, prob)
        (c, u), hist = _scan(step, (c0, u0), num_iter, self.config.checkpoint)
        _, _, pos, vel, acc = self._blocks(c)
        final = self._violation(pos, vel, acc, prob)
        history = Residuals(*(jnp.concatenate([h, f[None]]) for h, f in zip(hist, final)))
        lam = self._coefficient_multiplier(u, prob, dtype)
        return ProjectionState(xi=c.reshape(-1), lam=lam.reshape(-1), history=history, dual=u)


def _level_solver(solver: "ProjectionSolver", factor: float, iterations: int) -> "ProjectionSolver":
    cfg = solver.config
    scaled = cfg.replace(rho_obstacle=cfg.rho_obstacle * factor, rho_velocity=cfg.rho_velocity * factor,
                         rho_acceleration=cfg.rho_acceleration * factor, rho_lane=cfg.rho_lane * factor,
                         rho_schedule=(), iterations=iterations)
    return ProjectionSolver(scaled, solver.basis_config, solver.behaviour_config)


def _scan(step, carry, length: int, checkpoint: bool):
    """lax.scan of ``step``; with checkpoint, segments of ~sqrt(N) iterations (and each
    iteration within them) are rematerialised in reverse mode, so memory holds about
    2 sqrt(N) carries and one iteration's intermediates instead of N of each."""
    if not checkpoint:
        return jax.lax.scan(step, carry, None, length=length)
    step = jax.checkpoint(step)
    if length < 4:
        return jax.lax.scan(step, carry, None, length=length)
    seg = max(1, int(round(length ** 0.5)))
    outer, rest = divmod(length, seg)

    @jax.checkpoint
    def segment(c, _):
        return jax.lax.scan(step, c, None, length=seg)

    carry, hist = jax.lax.scan(segment, carry, None, length=outer)
    hist = jax.tree_util.tree_map(lambda h: h.reshape((outer * seg,) + h.shape[2:]), hist)
    if rest:
        carry, tail = jax.lax.scan(step, carry, None, length=rest)
        hist = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), hist, tail)
    return carry, hist


def project_batch(solver: ProjectionSolver, xi_star, scene: Scene, lam0=None, xi0=None,
                  iterations: int | None = None, dual0: Duals | None = None) -> ProjectionState:
    """Project a batch of anchors xi* (B, 2n) in one scene (lam0, xi0: (B, 2n); dual0
    batched Duals; or None). With ``config.chunk_size`` > 0, larger batches are processed
    in chunks of that size (vmapped within a chunk, sequential across chunks), which bounds
    memory; on the 2-core development machine it was not faster, so it is off by default."""
    def one(args):
        x, l0, x0, d0 = args
        return solver.run(x, scene, l0, x0, iterations, d0)

    args = (xi_star, lam0, xi0, dual0)
    chunk = solver.config.chunk_size
    if chunk and xi_star.shape[0] > chunk:
        return jax.lax.map(one, args, batch_size=chunk)
    return jax.vmap(one)(args)
