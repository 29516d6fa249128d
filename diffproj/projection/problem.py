"""The projection problem: its constants, its per-problem data and its constraint values.

``projection_matrices`` builds the float64 constants of the ADMM xi-step once per
configuration; ``build_problem`` casts one problem (anchor, scene) to the working dtype
outside the loop; ``violation`` and ``residuals`` measure ||F xi - Pi_C(F xi)|| per
constraint type; ``null_space_frame`` and ``constraint_functions`` describe the feasible
set to the polish and to implicit differentiation. The functions take the
``ProjectionSolver`` (its ``config``, ``matrices``, ``qp``) as first argument.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg

from ..basis import make_basis
from ..config import AdmmConfig, BasisConfig, BehaviourConfig, ProblemConfig, ProjectionConfig
from ..constraints import (
    acceleration_residual,
    lane_residual,
    obstacle_residual,
    safe_norm,
    velocity_residual,
)
from ..obstacles import predict_obstacles
from ..qp import qp_matrices
from ..scene import Scene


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


# normalised distance at which an empty obstacle slot sits (its dual then stays exactly 0)
_FAR = 1e8


class ProjectionMatrices(NamedTuple):
    """float64 constants of the xi-step, per axis and per obstacle count 0..K.

    F = [W; Wd; Wdd]; NV (K + 1, n, r) null-space eigenvectors; lam (K + 1, r) eigenvalues
    of N^T G N; P (K + 1, r, m) the equality-defect coupling V^T N^T G A^+; A^+ (n, m);
    lift (K + 1, n, n) = pinv(G), which maps multipliers to duals.
    """

    F: np.ndarray
    A_x: np.ndarray
    A_y: np.ndarray
    pinv_x: np.ndarray
    pinv_y: np.ndarray
    NV_x: np.ndarray
    NV_y: np.ndarray
    eig_x: np.ndarray
    eig_y: np.ndarray
    P_x: np.ndarray
    P_y: np.ndarray
    lift_x: np.ndarray
    lift_y: np.ndarray
    t: np.ndarray


def obstacle_metric(config: ProjectionConfig) -> tuple[float, float]:
    """Penalty weights (x, y) of the obstacle rows: (b/a, a/b), the ellipse's own metric."""
    return _metric(config.problem)


def _metric(problem: ProblemConfig) -> tuple[float, float]:
    return problem.ellipse_b / problem.ellipse_a, problem.ellipse_a / problem.ellipse_b


def projection_matrices(basis_config: BasisConfig, behaviour_config: BehaviourConfig,
                        config: ProjectionConfig) -> ProjectionMatrices:
    """The xi-step's constants, cached on what they depend on: the basis, the QP, the
    problem and the ADMM part (execution settings do not rebuild them)."""
    return _matrices(basis_config, behaviour_config, config.problem, config.admm)


@functools.lru_cache(maxsize=32)
def _matrices(basis_config: BasisConfig, behaviour_config: BehaviourConfig, problem: ProblemConfig,
              admm: AdmmConfig) -> ProjectionMatrices:
    basis = make_basis(basis_config)
    qpm = qp_matrices(basis_config, behaviour_config)
    n = basis.num_coefficients
    A_x = np.asarray(qpm.A[: qpm.num_eq_x, :n])
    A_y = np.asarray(qpm.A[qpm.num_eq_x:, n:])
    W, Wd, Wdd = basis.W, basis.Wd, basis.Wdd
    wx, wy = _metric(problem)
    base = admm.rho_velocity * Wd.T @ Wd + admm.rho_acceleration * Wdd.T @ Wdd
    WtW = W.T @ W
    out: dict = {k: [] for k in ("NV_x", "NV_y", "eig_x", "eig_y", "P_x", "P_y", "lift_x", "lift_y")}
    pinv = {"x": np.linalg.pinv(A_x), "y": np.linalg.pinv(A_y)}
    null = {"x": scipy.linalg.null_space(A_x), "y": scipy.linalg.null_space(A_y)}
    for count in range(problem.max_obstacles + 1):
        G = {"x": base + count * admm.rho_obstacle * wx * WtW,
             "y": base + count * admm.rho_obstacle * wy * WtW + admm.rho_lane * WtW}
        for axis in ("x", "y"):
            N = null[axis]
            S = N.T @ G[axis] @ N
            lam, V = np.linalg.eigh(0.5 * (S + S.T))
            lam = np.maximum(lam, 0.0)
            out[f"NV_{axis}"].append(N @ V)
            out[f"eig_{axis}"].append(lam)
            out[f"P_{axis}"].append(V.T @ N.T @ G[axis] @ pinv[axis])
            out[f"lift_{axis}"].append(np.linalg.pinv(G[axis], rcond=1e-12))
    mats = ProjectionMatrices(F=basis.stacked, A_x=A_x, A_y=A_y, pinv_x=pinv["x"], pinv_y=pinv["y"],
                              t=basis.t, **{k: np.stack(v) for k, v in out.items()})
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
    far_x: jax.Array  # (K, num) centres in normalised coordinates (x / a, y / b); empty slots
    far_y: jax.Array  # far away, so that the loop needs no mask
    mask: jax.Array  # (K, 1)
    lanes: jax.Array  # (2,)
    NV_x: jax.Array  # (n, r) for the active obstacle count
    NV_y: jax.Array
    eig_x: jax.Array  # (r,)
    eig_y: jax.Array
    P_x: jax.Array  # (r, m)
    P_y: jax.Array
    lift_x: jax.Array  # (n, n)
    lift_y: jax.Array
    # the xi-step of both axes as block matrices (x and y decouple), for the count:
    equality: jax.Array  # (2n, m) [A_x^T 0; 0 A_y^T]
    rhs: jax.Array  # (m,) [b_x, b_y]
    reduce: jax.Array  # (2n + m, r) [[NV_x 0; 0 NV_y]; [P_x^T 0; 0 P_y^T]]
    eig: jax.Array  # (r,) [eig_x, eig_y]
    expand: jax.Array  # (r + m, 2n) [[NV_x^T 0; 0 NV_y^T]; [pinv_x^T 0; 0 pinv_y^T]]


def as_floating(xi_star):
    """xi_star as a floating array (integers become the default float dtype)."""
    xi_star = jnp.asarray(xi_star)
    if not jnp.issubdtype(xi_star.dtype, jnp.floating):
        xi_star = xi_star.astype(jnp.result_type(float))
    return xi_star


def build_problem(solver, xi_star, scene: Scene) -> _Problem:
    """The ``_Problem`` of anchor xi* (2n,) in ``scene``, in xi*'s dtype."""
    dtype = xi_star.dtype
    mats = solver.matrices
    n = solver.num_coefficients
    scene = scene.astype(dtype)
    b = solver.qp.rhs(scene.ego)
    t = jnp.asarray(mats.t, dtype)
    obs_x, obs_y = predict_obstacles(scene.obstacles, t)
    count = jnp.clip(jnp.round(jnp.sum(scene.mask)).astype(jnp.int32), 0, solver.config.problem.max_obstacles)
    cast = functools.partial(jnp.asarray, dtype=dtype)
    mx = mats.A_x.shape[0]
    NV_x, NV_y = cast(mats.NV_x)[count], cast(mats.NV_y)[count]
    P_x, P_y = cast(mats.P_x)[count], cast(mats.P_y)[count]
    eig_x, eig_y = cast(mats.eig_x)[count], cast(mats.eig_y)[count]
    block = jax.scipy.linalg.block_diag
    return _Problem(
        anchor=xi_star.reshape(2, n), b_x=b[:mx], b_y=b[mx:], obs_x=obs_x, obs_y=obs_y,
        far_x=jnp.where(scene.mask[:, None] > 0, obs_x / solver.config.problem.ellipse_a, _FAR),
        far_y=jnp.where(scene.mask[:, None] > 0, obs_y / solver.config.problem.ellipse_b, _FAR),
        mask=scene.mask[:, None], lanes=scene.lanes,
        NV_x=NV_x, NV_y=NV_y, eig_x=eig_x, eig_y=eig_y, P_x=P_x, P_y=P_y,
        lift_x=cast(mats.lift_x)[count], lift_y=cast(mats.lift_y)[count],
        equality=block(cast(mats.A_x).T, cast(mats.A_y).T), rhs=b,
        reduce=jnp.concatenate([block(NV_x, NV_y), block(P_x.T, P_y.T)]),
        eig=jnp.concatenate([eig_x, eig_y]),
        expand=jnp.concatenate([block(NV_x.T, NV_y.T), block(cast(mats.pinv_x).T, cast(mats.pinv_y).T)]),
    )


def blocks(solver, c):
    """(F, num, pos, vel, acc) of coefficients c (2, n): samples (2, num) per derivative."""
    F = jnp.asarray(solver.matrices.F, c.dtype)
    num = F.shape[0] // 3
    Z = c @ F.T  # (2, 3 num): [pos, vel, acc] for x and y
    return F, num, Z[:, :num], Z[:, num:2 * num], Z[:, 2 * num:]


def sum_slots(a):
    """a (K, ...) summed over its leading (obstacle slot) axis as K - 1 elementwise adds, in
    slot order. Inside the projection loop XLA's CPU backend fuses these adds into the pass
    that computes ``a``, one vectorised loop over the samples, where a sum over the slots and
    the samples together becomes a reduce-window over a materialised B x K x N array
    (benchmarks/README.md)."""
    total = a[0]
    for k in range(1, a.shape[0]):
        total = total + a[k]
    return total


def violation(solver, pos, vel, acc, prob: _Problem, *, slots_first: bool = False) -> Residuals:
    """Norms of F xi - Pi_C(F xi) per constraint type: the constraint violation.

    ``slots_first``: the obstacle term's squares summed over the slots (``sum_slots``) and then
    over the samples, the projection loop's form (its per-iteration history); the default sums
    them in one reduction, and so keeps the rounding of the final violation, by which the
    planners select. The two differ by the rounding of the order of the sum only (a relative
    2.4e-7 on a float32 four-lane-dense batch)."""
    cfg = solver.config
    rox, roy = obstacle_residual(pos[0], pos[1], prob.obs_x, prob.obs_y, cfg.problem.ellipse_a, cfg.problem.ellipse_b)
    rvx, rvy = velocity_residual(vel[0], vel[1], cfg.problem.v_min, cfg.problem.v_max)
    rax, ray = acceleration_residual(acc[0], acc[1], cfg.problem.a_max)
    above, below = lane_residual(pos[1], prob.lanes[0], prob.lanes[1])
    squares = prob.mask * (rox * rox + roy * roy)
    return Residuals(
        obstacle=safe_norm(jnp.sum(sum_slots(squares)) if slots_first else jnp.sum(squares)),
        velocity=safe_norm(jnp.sum(rvx * rvx + rvy * rvy)),
        acceleration=safe_norm(jnp.sum(rax * rax + ray * ray)),
        lane=safe_norm(jnp.sum(above * above + below * below)),
    )


def residuals(solver, xi, scene: Scene) -> Residuals:
    """Constraint violation norms of coefficients xi (2n,) in a scene (no iteration)."""
    xi = jnp.asarray(xi)
    prob = build_problem(solver, xi, scene)
    _, _, pos, vel, acc = blocks(solver, xi.reshape(2, -1))
    return violation(solver, pos, vel, acc, prob)


def null_space_frame(solver, xi_star, scene: Scene):
    """(N (2n, r), x_p (2n,)): xi = x_p + N z satisfies the boundary equalities A xi = b
    for every z; N is orthonormal and block-diagonal (x, then y)."""
    xi_star = as_floating(xi_star)
    dtype = xi_star.dtype
    mats = solver.matrices
    prob = build_problem(solver, xi_star, scene)
    N_x, N_y = jnp.asarray(mats.NV_x[0], dtype), jnp.asarray(mats.NV_y[0], dtype)
    n, rx, ry = N_x.shape[0], N_x.shape[1], N_y.shape[1]
    N = jnp.zeros((2 * n, rx + ry), dtype).at[:n, :rx].set(N_x).at[n:, rx:].set(N_y)
    xp = jnp.concatenate([jnp.asarray(mats.pinv_x, dtype) @ prob.b_x, jnp.asarray(mats.pinv_y, dtype) @ prob.b_y])
    return N, xp


def constraint_functions(solver, xi, scene: Scene, *, at=None):
    """Constraint values c (m,) <= 0 of coefficients xi (2n,), one per row of the polish
    (obstacle slot x sample, speed, acceleration, [minimum speed], lane upper, lane
    lower), each scaled like the polish's row so that its gradient at a boundary point is
    the row's unit normal: obstacles (1 - r) / ||grad r|| (r the normalised radius; the
    scale is frozen at ``at``, default xi), speed ||v|| - v_max, acceleration ||a|| - a_max,
    lanes y - upper and lower - y. Unused obstacle slots give -1. Smooth away from r = 0
    and zero speed or acceleration, so jax.hessian of a weighted sum is finite."""
    cfg = solver.config
    xi = jnp.asarray(xi)
    at = xi if at is None else jnp.asarray(at, xi.dtype)
    prob = build_problem(solver, xi, scene)
    tiny = 1e-12

    def parts(c):
        _, _, pos, vel, acc = blocks(solver, c.reshape(2, -1))
        u = (pos[0][None] - prob.obs_x) / cfg.problem.ellipse_a
        v = (pos[1][None] - prob.obs_y) / cfg.problem.ellipse_b
        r = jnp.sqrt(jnp.maximum(u * u + v * v, tiny))
        grad_norm = jnp.sqrt(jnp.maximum((u / cfg.problem.ellipse_a) ** 2 + (v / cfg.problem.ellipse_b) ** 2, tiny)) / r
        return pos, vel, acc, r, grad_norm

    pos, vel, acc, r, _ = parts(xi)
    scale = jax.lax.stop_gradient(parts(at)[4])
    obstacle = jnp.where(prob.mask > 0, (1.0 - r) / scale, -1.0).reshape(-1)
    speed = jnp.sqrt(jnp.maximum(vel[0] ** 2 + vel[1] ** 2, tiny))
    accel = jnp.sqrt(jnp.maximum(acc[0] ** 2 + acc[1] ** 2, tiny))
    rows = [obstacle, speed - cfg.problem.v_max, accel - cfg.problem.a_max]
    if cfg.problem.v_min > 0:
        rows.append(cfg.problem.v_min - speed)
    rows += [pos[1] - prob.lanes[1], prob.lanes[0] - pos[1]]
    return jnp.concatenate(rows)
