"""The projection optimizer: the one implementation shared by every planner and by training.

Solves (approximately, by alternating minimisation on an augmented Lagrangian)

    minimize 1/2 ||xi - xi*||^2   s.t.  A xi = b,  collision ellipses,  speed and
                                        acceleration norm bounds,  lane bounds

for one problem; ``jax.vmap`` it over a batch (``project_batch`` does this for the common
case of one scene and many anchors). Each iteration

    r_k        = F xi_k - e(xi_k)                 closed-form projections (constraints.py)
    lam_{k+1}  = lam_k - rho F^T r_k
    xi_{k+1}   = argmin 1/2||xi - xi*||^2 - lam_{k+1}^T xi + rho/2 ||F xi - e(xi_k)||^2, A xi = b

The last line is an equality-constrained least squares whose KKT matrix depends only on
the configuration and the number of active obstacles, so its inverse is computed once, in
float64 with refinement, for every count 0..K. It is applied in *correction form*,
``xi_{k+1} = xi_k + M (g_k; b - A xi_k)`` with ``g_k = w (xi* - xi_k) + lam_{k+1} - rho F^T r_k``,
so float32 only ever multiplies small quantities (no cancellation of ~1e5-sized terms).
Sums over obstacles are taken before the single product with [W; Wd; Wdd].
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
    """Result of a run: final iterate and multipliers, and the residual history.

    xi: (2n,) coefficients [c_x, c_y];  lam: (2n,) multipliers (warm start for a next run);
    history: Residuals with fields of shape (N + 1,): entry k is the residual of iterate k
    (0 = the anchor xi* or the given start, N = the returned xi).
    """

    xi: jax.Array
    lam: jax.Array
    history: Residuals

    @property
    def iterations(self) -> int:
        return self.history.obstacle.shape[-1] - 1

    @property
    def residual(self) -> Residuals:
        """Residuals of the returned iterate."""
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
    out = {"x": ([], []), "y": ([], [])}
    for count in range(config.max_obstacles + 1):
        H_obs = base + count * config.rho_obstacle * W.T @ W
        for axis, H, A in (("x", H_obs, A_x), ("y", H_obs + lane, A_y)):
            me = A.shape[0]
            X = refined_solve(kkt_matrix(H, A), np.eye(n + me))
            out[axis][0].append(X[:n, :n])
            out[axis][1].append(X[:n, n:])
    mats = ProjectionMatrices(
        F=basis.stacked, A_x=A_x, A_y=A_y,
        Mx=np.stack(out["x"][0]), Mx_eq=np.stack(out["x"][1]),
        My=np.stack(out["y"][0]), My_eq=np.stack(out["y"][1]), t=basis.t,
    )
    for a in mats:
        a.setflags(write=False)
    return mats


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
        )

    # ---------------------------------------------------------------- one evaluation
    def _residuals(self, c, prob: _Problem):
        """(rho F^T r (2, n), Residuals of scalars) at coefficients c (2, n)."""
        cfg = self.config
        F = jnp.asarray(self.matrices.F, c.dtype)
        num = F.shape[0] // 3
        Z = c @ F.T  # (2, 3 num): [pos, vel, acc] for x and y
        x, xd, xdd = Z[0, :num], Z[0, num:2 * num], Z[0, 2 * num:]
        y, yd, ydd = Z[1, :num], Z[1, num:2 * num], Z[1, 2 * num:]
        obs_x, obs_y, obs_sq = _obstacle_sums(x, y, prob, cfg.ellipse_a, cfg.ellipse_b)
        rvx, rvy = velocity_residual(xd, yd, cfg.v_min, cfg.v_max)
        rax, ray = acceleration_residual(xdd, ydd, cfg.a_max)
        above, below = lane_residual(y, prob.lanes[0], prob.lanes[1])
        norms = Residuals(
            obstacle=safe_norm(obs_sq),
            velocity=safe_norm(jnp.sum(rvx * rvx + rvy * rvy)),
            acceleration=safe_norm(jnp.sum(rax * rax + ray * ray)),
            lane=safe_norm(jnp.sum(above * above + below * below)),
        )
        # rho F^T r without concatenating: one product per block of F = [W; Wd; Wdd]
        pos = jnp.stack([cfg.rho_obstacle * obs_x,
                         cfg.rho_obstacle * obs_y + cfg.rho_lane * (above - below)])
        vel = cfg.rho_velocity * jnp.stack([rvx, rvy])
        acc = cfg.rho_acceleration * jnp.stack([rax, ray])
        FtR = pos @ F[:num] + vel @ F[num:2 * num] + acc @ F[2 * num:]
        return FtR, norms

    def _step(self, prob: _Problem, carry, _):
        c, lam = carry
        FtR, norms = self._residuals(c, prob)
        lam = lam - FtR
        g = self.config.rho_anchor * (prob.anchor - c) + lam - FtR
        A_x = jnp.asarray(self.matrices.A_x, c.dtype)
        A_y = jnp.asarray(self.matrices.A_y, c.dtype)
        dx = prob.Mx @ g[0] + prob.Mx_eq @ (prob.b_x - A_x @ c[0])
        dy = prob.My @ g[1] + prob.My_eq @ (prob.b_y - A_y @ c[1])
        return (c + jnp.stack([dx, dy]), lam), norms

    # ---------------------------------------------------------------- public API
    def residuals(self, xi, scene: Scene) -> Residuals:
        """Constraint residual norms of coefficients xi (2n,) in a scene (no iteration)."""
        xi = jnp.asarray(xi)
        prob = self._problem(xi, scene)
        return self._residuals(xi.reshape(2, -1), prob)[1]

    def run(self, xi_star, scene: Scene, lam0=None, xi0=None, iterations: int | None = None) -> ProjectionState:
        """Project anchor xi* (2n,) in ``scene``; optional warm start lam0, xi0 (2n,).

        ``iterations`` overrides the config (it is static: a new value recompiles).
        """
        xi_star = jnp.asarray(xi_star)
        if not jnp.issubdtype(xi_star.dtype, jnp.floating):
            xi_star = xi_star.astype(jnp.result_type(float))
        dtype = xi_star.dtype
        n = self.num_coefficients
        num_iter = self.config.iterations if iterations is None else int(iterations)
        prob = self._problem(xi_star, scene)
        c0 = prob.anchor if xi0 is None else jnp.asarray(xi0, dtype).reshape(2, n)
        lam = jnp.zeros_like(c0) if lam0 is None else jnp.asarray(lam0, dtype).reshape(2, n)
        step = functools.partial(self._step, prob)
        if self.config.checkpoint:
            step = jax.checkpoint(step)
        (c, lam), hist = jax.lax.scan(step, (c0, lam), None, length=num_iter)
        final = self._residuals(c, prob)[1]
        history = Residuals(*(jnp.concatenate([h, f[None]]) for h, f in zip(hist, final)))
        return ProjectionState(xi=c.reshape(-1), lam=lam.reshape(-1), history=history)


def _add3(a, b):
    return a[0] + b[0], a[1] + b[1], a[2] + b[2]


def _obstacle_sums(x, y, prob: _Problem, a: float, b: float):
    """(sum_i r_x,i (num,), sum_i r_y,i (num,), sum_i,t ||r_i(t)||^2 ()) over active obstacles.

    One variadic reduction over the obstacle axis, so the (K, num) residuals are computed
    once and never stored (three separate sums made XLA recompute or store them).
    """
    rx, ry = obstacle_residual(x, y, prob.obs_x, prob.obs_y, a, b)
    rx = rx * prob.mask
    ry = ry * prob.mask
    zero = jnp.zeros((), x.dtype)
    sx, sy, sq = jax.lax.reduce((rx, ry, rx * rx + ry * ry), (zero, zero, zero), _add3, (0,))
    return sx, sy, jnp.sum(sq)


def project_batch(solver: ProjectionSolver, xi_star, scene: Scene, lam0=None, xi0=None,
                  iterations: int | None = None) -> ProjectionState:
    """Project a batch of anchors xi* (B, 2n) in one scene (lam0, xi0: (B, 2n) or None)."""
    def one(x, l0, x0):
        return solver.run(x, scene, l0, x0, iterations)

    def axes(v):
        return None if v is None else 0

    return jax.vmap(one, in_axes=(0, axes(lam0), axes(xi0)))(xi_star, lam0, xi0)
