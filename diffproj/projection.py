"""The projection optimizer: the one implementation shared by every planner and by training.

Solves, for one problem (``jax.vmap`` it, or use ``project_batch``),

    minimize 1/2 ||xi - xi*||^2   s.t.  A xi = b,  collision ellipses,  speed and
                                        acceleration norm bounds,  lane bounds

in the paper's reformulation ``F xi = e, e in C`` (F = [W; Wd; Wdd] per constraint block,
C the product of the constraint sets, whose projections are closed form: constraints.py)
by ADMM with *unscaled* duals y (one per constraint row) and a penalty that grows:

    z_k      = F xi_k + y_k / rho_k            (per row; rho_k = s_k * rho_row)
    e_k      = Pi_C(z_k)                        (closed form, in the row's metric)
    y_{k+1}  = rho_k (z_k - e_k)
    xi_{k+1} = argmin w/2 ||xi - xi*||^2 + 1/2 ||F xi - e_k + y_{k+1} / rho_k||^2_rho  s.t. A xi = b

**Metric consistency (v2).** The obstacle step moves a point radially to the ellipse
boundary in the normalised coordinates (dx / a, dy / b): that is the exact projection onto
the ellipse's exterior in the metric diag(1/a^2, 1/b^2), not in the Euclidean one. ADMM's
fixed points are KKT points only when the penalty uses the same metric as the projection,
so the obstacle rows are penalised with rho_o * b/a on x and rho_o * a/b on y (the ratio is
b^2/a^2 = (1/a^2)/(1/b^2); the geometric mean keeps rho_o's scale). At a fixed point,
F xi = e and y = rho (z - e) with z - e along (e_x - c_x, e_y - c_y) in normalised
coordinates, so the weighted dual (y_x, y_y) is parallel to ((e_x - c_x)/a^2,
(e_y - c_y)/b^2): the ellipse's outward normal. Then w (xi - xi*) + F^T y + A^T nu = 0 is the
KKT stationarity of the projection with multipliers mu >= 0 on the active ellipse rows.
With a Euclidean penalty (v1) the dual pointed along (p - c) instead, and feasible points
that are not optimal were fixed points (measured: 5 % above Ipopt after 100,000 iterations).

**Penalty continuation.** One factor s_k scales every row's penalty; it grows
geometrically from ``rho_growth[0]`` to ``rho_growth[1]`` over the run (the ramp), then
stays. Low penalties first let the iterate find a good side of each obstacle, high ones
then drive the violation to zero (docs/convergence.md has the suite numbers). Because the
duals are unscaled, changing s costs nothing.

**The xi-step as a matrix product for any s.** With N an orthonormal basis of null(A) and
G the penalty Gram matrix for the active obstacle count (x and y decouple), the reduced
Hessian is N^T (w I + s G) N = V diag(w + s lambda) V^T with V, lambda from one float64
eigendecomposition of N^T G N per count. The step in correction form is

    xi_{k+1} = xi_k - NV diag(1 / (w + s lambda)) (NV^T g_k + s P r_k) + A^+ r_k,

    g_k = w (xi_k - xi*) + F^T (2 y_{k+1} - y_k),   r_k = b - A xi_k,   P = V^T N^T G A^+,

so float32 only multiplies small corrections by well-conditioned (orthogonal) factors.
The coefficient-space multiplier ``lam = -F^T y`` (2n,) is returned and accepted as a warm
start (lifted to duals by a least-squares map), as the learned planners need; ``dual`` is
the exact state.

**The loop's layout.** On a CPU the iteration is bound by its passes over the
B x K x N obstacle duals and by the number of separate loops XLA makes of it, so the loop
carries the duals packed (``_Carry``; ``Duals`` stays the public form):
- the obstacle duals as one complex array u + i v, scaled to the ellipse's normalised
  coordinates (y_x = rho_x(s) a u, y_y = rho_y(s) b v, at the s that made them; a change
  of s multiplies z's dual term by s_old / s_new). The obstacle step is then
  u_new = -z max(1/|z| - 1, 0) on z = pos / (a, b) + u s_old / s_new - centre / (a, b):
  one fused loop that reads and writes each dual once, with no mask (empty slots sit at a
  far centre, where the step is exactly 0);
- the speed, acceleration and lane duals as two real arrays (x, y) in the row order of
  F xi, one pass for all three (each row a norm bound lo <= |.| <= hi and a lane clip);
- F^T y, so that the gradient's F^T (2 y_{k+1} - y_k) never re-reads the previous duals
  (XLA can then update them in place instead of copying them every iteration);
- and the xi-step of both axes as three products with block matrices.
Measured on a 2-core Intel AVX-512 machine (float32, batch 1000 x 100 iterations, planner
mode): about 345 ms with the duals unpacked, 176-190 ms packed (benchmarks/README.md);
``project_batch`` splitting the batch across one host CPU device per core: 128-134 ms.

Two modes of one iteration: ``run`` (a fixed number of iterations, ``lax.scan``: planners
and training; jit, vmap, grad, checkpointing) and ``solve`` (``lax.while_loop`` until the
violation and the step fall below tolerances, with the iterations used and a status).
"""

from __future__ import annotations

import enum
import functools
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg
from jax.sharding import Mesh, PartitionSpec

from .basis import make_basis
from .config import BasisConfig, BehaviourConfig, ProjectionConfig
from .constraints import (
    acceleration_residual,
    lane_residual,
    norm_bound_residual,
    normalised_obstacle_residual,
    obstacle_residual,
    safe_inverse_norm,
    safe_norm,
    velocity_residual,
)
from .obstacles import predict_obstacles  # noqa: F401  (re-exported: diffproj.projection.predict_obstacles)
from .polish import solve_inequality_qp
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


class Duals(NamedTuple):
    """Unscaled ADMM duals y, one per constraint row (units: penalty x the row's unit).

    obstacle_x, obstacle_y (K, num): per obstacle slot; velocity_x/_y, acceleration_x/_y
    (num,); lane (num,) for lower <= y <= upper (positive pushes down, negative up).
    The loop carries them packed (``_Carry``); this is the form users see and pass back.
    """

    obstacle_x: jax.Array
    obstacle_y: jax.Array
    velocity_x: jax.Array
    velocity_y: jax.Array
    acceleration_x: jax.Array
    acceleration_y: jax.Array
    lane: jax.Array


class _Carry(NamedTuple):
    """The duals as the loop carries them (``ProjectionSolver._pack`` / ``_unpack``).

    obstacle (K, num) complex: the obstacle duals scaled to the ellipse's normalised
      coordinates, u + i v with y_x = rho_x(s) a u and y_y = rho_y(s) b v at the penalty
      factor s = ``scale`` of the iteration that made them; one complex array, so the
      B x K x N pass is a single fused loop that reads and writes each dual once;
    rows (x, y), each (3 num,): the other duals in the row order of F xi ([lane |
      velocity | acceleration]; the lane duals are y-only, their x part is 0), two arrays
      so that their pass reads F xi and writes them, and their pull F^T y is two products,
      with no reshuffle;
    pull (2, n) = F^T y, the duals' pull in coefficient space, carried so that the xi-step
      never re-reads the previous duals (and XLA updates them in place);
    scale () the penalty factor s that ``obstacle`` refers to.
    """

    obstacle: jax.Array
    rows: tuple[jax.Array, jax.Array]
    pull: jax.Array
    scale: jax.Array


class SolverState(NamedTuple):
    """The iteration's full state: continue a run exactly from it (``run(..., state=)``).

    xi (2n,) the iterate; dual the ADMM duals; iteration () int32 iterations done; ramp ()
    int32 iterations over which the penalty factor grows (fixed at ``init``).
    """

    xi: jax.Array
    dual: Duals
    iteration: jax.Array
    ramp: jax.Array


class ProjectionState(NamedTuple):
    """Result of ``run``.

    xi: (2n,) coefficients [c_x, c_y] of the returned iterate;
    lam: (2n,) coefficient-space multipliers -F^T y (warm start for a next run);
    history: Residuals with fields (N + 1,): entry k is the constraint violation
      ||F xi_k - Pi_C(F xi_k)|| of iterate k per constraint type (0 = the start, e.g. the QP
      output; N = the returned xi); with ``ProjectionConfig.history=False`` only the last
      entry, fields (1,);
    dual: the ADMM duals (exact warm start);
    state: the SolverState to continue from.
    """

    xi: jax.Array
    lam: jax.Array
    history: Residuals
    dual: Duals
    state: SolverState

    @property
    def iterations(self) -> int:
        """Iterations recorded in ``history`` (0 without history; ``state.iteration`` counts)."""
        return self.history.obstacle.shape[-1] - 1

    @property
    def residual(self) -> Residuals:
        """Constraint violation of the returned iterate."""
        return Residuals(*(h[..., -1] for h in self.history))


#: Fractions of the penalty ramp at which the ADMM iterate is taken as a start for ``polish``
#: (``run_polished``, ``solve(..., polish=True)``). The early iterates, at low penalty, lie
#: in other basins than the final one; polishing from all three and keeping the best raised
#: the suite headline from 126 to 132 of 139 (125 to 131 against compare's later references;
#: docs/convergence.md, "Polish starts").
POLISH_STARTS = (0.1, 0.25, 1.0)


def _start_iterations(ramp: int, starts) -> tuple[int, ...]:
    """Iteration counts (sorted, unique, >= 1 where ramp >= 1) for ramp fractions ``starts``."""
    its = sorted({max(min(int(round(float(f) * ramp)), ramp), min(1, ramp)) for f in starts})
    return tuple(its)


class SolveStatus(enum.IntEnum):
    """Per-sample outcome of ``ProjectionSolver.solve``."""

    CONVERGED = 0  # violation <= tol and relative step <= step_tol
    ITERATION_LIMIT = 1  # max_iterations reached first
    STALLED = 2  # the penalty ramp is over, the step is ~0, and the violation is still > tol


class SolveResult(NamedTuple):
    """Result of ``solve``: xi, lam, dual as in ProjectionState; residual (Residuals of xi);
    iterations () int32 used; status () int32 (SolveStatus); step () relative size of the
    last step ||xi_k - xi_{k-1}|| / max(1, ||xi_k||); polished () bool, whether xi comes
    from ``polish`` (``solve(..., polish=True)``)."""

    xi: jax.Array
    lam: jax.Array
    dual: Duals
    residual: Residuals
    iterations: jax.Array
    status: jax.Array
    step: jax.Array
    polished: jax.Array | bool = False


class PolishResult(NamedTuple):
    """Result of ``polish``: xi (2n,) the chosen point (the input when no polished iterate
    beat it); residual (Residuals of xi); objective () 1/2 ||xi - xi*||^2; polished () bool,
    whether xi comes from the polish; steps () int32, the convex steps taken to reach xi;
    qp_gap () mean complementarity of the last convex subproblem (its accuracy)."""

    xi: jax.Array
    residual: Residuals
    objective: jax.Array
    polished: jax.Array
    steps: jax.Array
    qp_gap: jax.Array
    start: jax.Array | int = 0


def polish_tier(residual_total, tol):
    """0: feasible to 1e-3 tol (the level polished iterates reach), 1: within tol, 2: not."""
    return jnp.where(residual_total <= 1e-3 * tol, 0, jnp.where(residual_total <= tol, 1, 2))


def best_start(results: PolishResult, tol: float):
    """Index of the best of m polished answers (PolishResult with a leading axis m): the
    lowest feasibility tier (``polish_tier``), then within tiers 0 and 1 the lowest
    objective (different starts end at different local minima; the lower one is the better
    answer to the projection), in tier 2 the lowest c_res. Ties go to the later start."""
    t = polish_tier(results.residual.total, tol)
    value = jnp.where(t < 2, results.objective, results.residual.total)
    value = jnp.where(t == jnp.min(t), value, jnp.inf)
    m = value.shape[0]
    return (m - 1 - jnp.argmin(value[::-1])).astype(jnp.int32)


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
    return config.ellipse_b / config.ellipse_a, config.ellipse_a / config.ellipse_b


@functools.lru_cache(maxsize=32)
def projection_matrices(basis_config: BasisConfig, behaviour_config: BehaviourConfig,
                        config: ProjectionConfig) -> ProjectionMatrices:
    basis = make_basis(basis_config)
    qpm = qp_matrices(basis_config, behaviour_config)
    n = basis.num_coefficients
    A_x = np.asarray(qpm.A[: qpm.num_eq_x, :n])
    A_y = np.asarray(qpm.A[qpm.num_eq_x:, n:])
    W, Wd, Wdd = basis.W, basis.Wd, basis.Wdd
    wx, wy = obstacle_metric(config)
    base = config.rho_velocity * Wd.T @ Wd + config.rho_acceleration * Wdd.T @ Wdd
    WtW = W.T @ W
    out: dict = {k: [] for k in ("NV_x", "NV_y", "eig_x", "eig_y", "P_x", "P_y", "lift_x", "lift_y")}
    pinv = {"x": np.linalg.pinv(A_x), "y": np.linalg.pinv(A_y)}
    null = {"x": scipy.linalg.null_space(A_x), "y": scipy.linalg.null_space(A_y)}
    for count in range(config.max_obstacles + 1):
        G = {"x": base + count * config.rho_obstacle * wx * WtW,
             "y": base + count * config.rho_obstacle * wy * WtW + config.rho_lane * WtW}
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


class ProjectionSolver(eqx.Module):
    """Hyperparameters of the projection; all numerics are pure functions of these.

    ``init`` / ``step`` / ``run`` / ``solve`` act on one problem; ``jax.vmap`` them (or use
    ``project_batch``) for many. Inputs keep their dtype (float32 or float64); jit, vmap
    and grad compose.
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
        obs_x, obs_y = predict_obstacles(scene.obstacles, t)
        count = jnp.clip(jnp.round(jnp.sum(scene.mask)).astype(jnp.int32), 0, self.config.max_obstacles)
        cast = functools.partial(jnp.asarray, dtype=dtype)
        mx = mats.A_x.shape[0]
        NV_x, NV_y = cast(mats.NV_x)[count], cast(mats.NV_y)[count]
        P_x, P_y = cast(mats.P_x)[count], cast(mats.P_y)[count]
        eig_x, eig_y = cast(mats.eig_x)[count], cast(mats.eig_y)[count]
        block = jax.scipy.linalg.block_diag
        return _Problem(
            anchor=xi_star.reshape(2, n), b_x=b[:mx], b_y=b[mx:], obs_x=obs_x, obs_y=obs_y,
            far_x=jnp.where(scene.mask[:, None] > 0, obs_x / self.config.ellipse_a, _FAR),
            far_y=jnp.where(scene.mask[:, None] > 0, obs_y / self.config.ellipse_b, _FAR),
            mask=scene.mask[:, None], lanes=scene.lanes,
            NV_x=NV_x, NV_y=NV_y, eig_x=eig_x, eig_y=eig_y, P_x=P_x, P_y=P_y,
            lift_x=cast(mats.lift_x)[count], lift_y=cast(mats.lift_y)[count],
            equality=block(cast(mats.A_x).T, cast(mats.A_y).T), rhs=b,
            reduce=jnp.concatenate([block(NV_x, NV_y), block(P_x.T, P_y.T)]),
            eig=jnp.concatenate([eig_x, eig_y]),
            expand=jnp.concatenate([block(NV_x.T, NV_y.T), block(cast(mats.pinv_x).T, cast(mats.pinv_y).T)]),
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

    def penalty_factor(self, iteration, ramp, dtype=jnp.float32):
        """s_k: geometric from rho_growth[0] at k = 0 to rho_growth[1] at k >= ramp."""
        s0, s1 = (float(v) for v in self.config.rho_growth)
        if s0 == s1:
            return jnp.asarray(s0, dtype)
        frac = jnp.clip(jnp.asarray(iteration, dtype) / jnp.maximum(jnp.asarray(ramp, dtype), 1.0), 0.0, 1.0)
        return jnp.asarray(s0, dtype) * jnp.asarray(s1 / s0, dtype) ** frac

    def _iterate(self, prob: _Problem, c, y: _Carry, s):
        """One ADMM iteration at penalty factor s: returns (xi_{k+1}, y_{k+1}, violation of xi_k).

        Laid out for few, large fused loops (benchmarks/README.md): one B x K x N
        pass over the scaled complex obstacle duals, one pass over the other rows in the
        layout of F xi, one product with F for the duals' pull, and the xi-step of both axes
        as three block products."""
        cfg = self.config
        F, num, pos, vel, acc = self._blocks(c)
        norms = self._violation(pos, vel, acc, prob)
        a, b = cfg.ellipse_a, cfg.ellipse_b
        wx, wy = obstacle_metric(cfg)
        r_ox, r_oy = s * cfg.rho_obstacle * wx, s * cfg.rho_obstacle * wy
        # obstacles, in normalised coordinates: z = F xi + y / rho is (pos / (a, b) + ratio U)
        # with U the carried scaled duals; the exterior projection of z is radial there, so
        # the new scaled dual is z - Pi(z) = -z max(1/|z| - 1, 0) (exact: constraints.py's
        # obstacle_residual divided by (a, b)); at |z| <= 1e-6 the push is along +x
        ratio = y.scale / s
        un = (pos[0] * (1.0 / a))[None] + ratio * jnp.real(y.obstacle) - prob.far_x
        vn = (pos[1] * (1.0 / b))[None] + ratio * jnp.imag(y.obstacle) - prob.far_y
        obstacle = jax.lax.complex(*normalised_obstacle_residual(un, vn))
        # the speed, acceleration and lane rows in one pass, x and y per row of F xi:
        # per row a norm bound lo <= ||(x, y)|| <= hi and a lane clip of y (each inactive
        # where it does not apply)
        r_v, r_a, r_l = s * cfg.rho_velocity, s * cfg.rho_acceleration, s * cfg.rho_lane
        big = 1e30
        dtype = c.dtype
        block = lambda p, v, q: jnp.concatenate([jnp.full(num, p, dtype), jnp.full(num, v, dtype),
                                                 jnp.full(num, q, dtype)])
        rho_row = block(r_l, r_v, r_a)
        inv_row = block(1.0 / r_l, 1.0 / r_v, 1.0 / r_a)
        lane_lo = jnp.pad(jnp.full(num, prob.lanes[0], dtype), (0, 2 * num), constant_values=-big)
        lane_hi = jnp.pad(jnp.full(num, prob.lanes[1], dtype), (0, 2 * num), constant_values=big)
        Z = jnp.concatenate([pos, vel, acc], axis=1)  # (2, 3 num)
        zx = Z[0] + y.rows[0] * inv_row
        zy = Z[1] + y.rows[1] * inv_row
        qx, qy = norm_bound_residual(zx, zy, block(0.0, cfg.v_min, 0.0), block(big, cfg.v_max, cfg.a_max),
                                     block(0.0, 1.0 if cfg.v_min > 0 else 0.0, 0.0))
        rows = (rho_row * qx, rho_row * (qy + (zy - jnp.clip(zy, lane_lo, lane_hi))))
        total = jnp.sum(obstacle, axis=0)
        # F^T y_{k+1}, (2, n): the rows' pull plus the obstacles' (their rows are W's)
        W = F[:num]
        pull = jnp.stack([rows[0] @ F + (r_ox * a * jnp.real(total)) @ W,
                          rows[1] @ F + (r_oy * b * jnp.imag(total)) @ W])
        # gradient of the xi-step's objective at xi_k: w (xi - xi*) + F^T (2 y_{k+1} - y_k);
        # then the null-space step with the equality defect r = b - A xi_k (module docstring)
        w = cfg.rho_anchor
        g = (w * (c - prob.anchor) + 2.0 * pull - y.pull).reshape(-1)
        cf = c.reshape(-1)
        rb = prob.rhs - cf @ prob.equality
        t = jnp.concatenate([g, s * rb]) @ prob.reduce
        d = t / (w + s * prob.eig)
        c1 = cf + jnp.concatenate([-d, rb]) @ prob.expand
        return c1.reshape(c.shape), _Carry(obstacle, rows, pull, jnp.asarray(s, dtype) + 0 * y.scale), norms

    def _pack(self, y: Duals, prob: _Problem, s) -> _Carry:
        """Duals -> the loop's carry (``_Carry``) at penalty factor s; empty slots are masked."""
        cfg = self.config
        wx, wy = obstacle_metric(cfg)
        rows = (jnp.concatenate([jnp.zeros_like(y.lane), y.velocity_x, y.acceleration_x]),
                jnp.concatenate([y.lane, y.velocity_y, y.acceleration_y]))
        lam = self._coefficient_multiplier(y, prob, y.lane.dtype)
        ux = y.obstacle_x * prob.mask / (s * cfg.rho_obstacle * wx * cfg.ellipse_a)
        uy = y.obstacle_y * prob.mask / (s * cfg.rho_obstacle * wy * cfg.ellipse_b)
        return _Carry(jax.lax.complex(ux, uy), rows, -lam, jnp.asarray(s, y.lane.dtype))

    def _unpack(self, y: _Carry) -> Duals:
        cfg = self.config
        wx, wy = obstacle_metric(cfg)
        rx, ry = y.rows
        num = rx.shape[-1] // 3
        sx, sy = y.scale * cfg.rho_obstacle * wx * cfg.ellipse_a, y.scale * cfg.rho_obstacle * wy * cfg.ellipse_b
        return Duals(sx * jnp.real(y.obstacle), sy * jnp.imag(y.obstacle), rx[num:2 * num], ry[num:2 * num],
                     rx[2 * num:], ry[2 * num:], ry[:num])

    # ---------------------------------------------------------------- multipliers
    def zero_duals(self, dtype=jnp.float32) -> Duals:
        K, num = self.config.max_obstacles, self.basis_config.num_samples
        return Duals(jnp.zeros((K, num), dtype), jnp.zeros((K, num), dtype),
                     *(jnp.zeros(num, dtype) for _ in range(5)))

    def _coefficient_multiplier(self, y: Duals, prob: _Problem, dtype) -> jax.Array:
        """lam = -F^T y (2, n): the duals' net pull in coefficient space."""
        F = jnp.asarray(self.matrices.F, dtype)
        num = F.shape[0] // 3
        W, Wd, Wdd = F[:num], F[num:2 * num], F[2 * num:]
        px = jnp.sum(y.obstacle_x * prob.mask, axis=0)
        py = jnp.sum(y.obstacle_y * prob.mask, axis=0) + y.lane
        lx = px @ W + y.velocity_x @ Wd + y.acceleration_x @ Wdd
        ly = py @ W + y.velocity_y @ Wd + y.acceleration_y @ Wdd
        return -jnp.stack([lx, ly])

    def _lift(self, lam, prob: _Problem, dtype) -> Duals:
        """Duals y = -R F pinv(G) lam (R the rows' penalties), so that -F^T y = lam."""
        cfg = self.config
        F = jnp.asarray(self.matrices.F, dtype)
        num = F.shape[0] // 3
        d = jnp.stack([prob.lift_x @ lam[0], prob.lift_y @ lam[1]])  # (2, n)
        pos, vel, acc = -d @ F[:num].T, -d @ F[num:2 * num].T, -d @ F[2 * num:].T
        K = self.config.max_obstacles
        wx, wy = obstacle_metric(cfg)
        ox = jnp.broadcast_to(cfg.rho_obstacle * wx * pos[0][None], (K, num)) * prob.mask
        oy = jnp.broadcast_to(cfg.rho_obstacle * wy * pos[1][None], (K, num)) * prob.mask
        return Duals(ox, oy, cfg.rho_velocity * vel[0], cfg.rho_velocity * vel[1],
                     cfg.rho_acceleration * acc[0], cfg.rho_acceleration * acc[1], cfg.rho_lane * pos[1])

    # ---------------------------------------------------------------- public API
    def residuals(self, xi, scene: Scene) -> Residuals:
        """Constraint violation norms of coefficients xi (2n,) in a scene (no iteration)."""
        xi = jnp.asarray(xi)
        prob = self._problem(xi, scene)
        _, _, pos, vel, acc = self._blocks(xi.reshape(2, -1))
        return self._violation(pos, vel, acc, prob)

    @staticmethod
    def _float(xi_star):
        xi_star = jnp.asarray(xi_star)
        if not jnp.issubdtype(xi_star.dtype, jnp.floating):
            xi_star = xi_star.astype(jnp.result_type(float))
        return xi_star

    def init(self, xi_star, scene: Scene, *, xi0=None, duals: Duals | None = None, lam=None,
             ramp: int | None = None) -> SolverState:
        """Starting state for anchor xi* (2n,): iterate ``xi0`` (default xi*); duals from
        ``duals`` (exact) or ``lam`` (2n,) coefficient-space multipliers (lifted), else 0.
        ``ramp``: iterations over which the penalty grows (default ``config.iterations``)."""
        xi_star = self._float(xi_star)
        dtype = xi_star.dtype
        n = self.num_coefficients
        prob = self._problem(xi_star, scene)
        c0 = prob.anchor if xi0 is None else jnp.asarray(xi0, dtype).reshape(2, n)
        if duals is not None:
            y0 = Duals(*(jnp.asarray(a, dtype) for a in duals))
        elif lam is not None:
            y0 = self._lift(jnp.asarray(lam, dtype).reshape(2, n), prob, dtype)
        else:
            # derived from c0 (not fresh constants) so that the carry has the same type as
            # the scan's output under shard_map, where the batch axis is "varying"
            y0 = jax.tree_util.tree_map(lambda a: a + jnp.zeros_like(c0[0, 0]), self.zero_duals(dtype))
        ramp = self.config.iterations if ramp is None else int(ramp)
        zero = jnp.zeros((), jnp.int32) + jnp.zeros_like(c0[0, 0]).astype(jnp.int32)
        return SolverState(xi=c0.reshape(-1), dual=y0, iteration=zero, ramp=zero + ramp)

    def step(self, xi_star, scene: Scene, state: SolverState) -> SolverState:
        """One iteration from ``state`` (pure; the problem data are rebuilt from xi*, scene)."""
        xi_star = self._float(xi_star)
        prob = self._problem(xi_star, scene)
        s = self.penalty_factor(state.iteration, state.ramp, xi_star.dtype)
        c, y, _ = self._iterate(prob, state.xi.reshape(2, -1), self._pack(state.dual, prob, s), s)
        return SolverState(c.reshape(-1), self._unpack(y), state.iteration + 1, state.ramp)

    def run(self, xi_star, scene: Scene, lam0=None, xi0=None, iterations: int | None = None,
            dual0: Duals | None = None, *, state: SolverState | None = None,
            ramp: int | None = None) -> ProjectionState:
        """Project anchor xi* (2n,) in ``scene`` for a fixed number of iterations.

        Warm starts: ``xi0`` (2n,) initial iterate (default xi*); ``dual0`` exact duals from
        a previous state; or ``lam0`` (2n,) coefficient-space multipliers, lifted to duals;
        or ``state`` (a SolverState) to continue a run exactly, penalty ramp included.
        ``iterations`` overrides the config (it is static: a new value recompiles); without
        ``state`` the penalty ramp spans these iterations, or ``ramp`` (static) iterations
        when given (a run that another continues, as the planner's batch restarts do).
        """
        xi_star = self._float(xi_star)
        dtype = xi_star.dtype
        num_iter = self.config.iterations if iterations is None else int(iterations)
        if state is None:
            state = self.init(xi_star, scene, xi0=xi0, duals=dual0, lam=lam0,
                              ramp=num_iter if ramp is None else int(ramp))
        prob = self._problem(xi_star, scene)

        record = self.config.history

        def body(carry, _):
            c, y, k = carry
            s = self.penalty_factor(k, state.ramp, dtype)
            c1, y1, norms = self._iterate(prob, c, y, s)
            # without history the norms are unused and the scan drops their computation
            return (c1, y1, k + 1), (norms if record else None)

        c0 = state.xi.reshape(2, -1).astype(dtype)
        s0 = self.penalty_factor(state.iteration, state.ramp, dtype)
        (c, yc, k), hist = _scan(body, (c0, self._pack(state.dual, prob, s0), state.iteration), num_iter,
                                 self.config.checkpoint)
        y = self._unpack(yc)
        _, _, pos, vel, acc = self._blocks(c)
        final = self._violation(pos, vel, acc, prob)
        if record:
            history = Residuals(*(jnp.concatenate([h, f[None]]) for h, f in zip(hist, final)))
        else:
            history = Residuals(*(f[None] for f in final))
        lam = -yc.pull
        out = SolverState(c.reshape(-1), y, k, state.ramp)
        return ProjectionState(xi=out.xi, lam=lam.reshape(-1), history=history, dual=y, state=out)

    def solve(self, xi_star, scene: Scene, *, tol: float | None = None, step_tol: float | None = None,
              max_iterations: int | None = None, xi0=None, duals: Duals | None = None,
              lam=None, polish: bool = False) -> SolveResult:
        """Iterate until the violation c_res <= ``tol`` and the relative step <= ``step_tol``
        (defaults: diffproj.tolerances for the dtype), or ``max_iterations`` (default
        3 x config.iterations). The penalty ramp spans ``config.iterations``. Under vmap
        every sample stops on its own (finished samples are frozen). With ``polish``, the
        answer is then refined by ``polish`` (float64 recommended); the status becomes
        CONVERGED when the polished answer meets ``tol``. ``dual`` and ``lam`` stay those
        of the ADMM iterate."""
        from .tolerances import tolerances_for

        xi_star = self._float(xi_star)
        dtype = xi_star.dtype
        tols = tolerances_for(dtype)
        tol = tols.projection_residual if tol is None else float(tol)
        step_tol = tols.projection_step if step_tol is None else float(step_tol)
        max_iterations = 3 * max(self.config.iterations, 1) if max_iterations is None else int(max_iterations)
        init = self.init(xi_star, scene, xi0=xi0, duals=duals, lam=lam)
        prob = self._problem(xi_star, scene)
        c0 = init.xi.reshape(2, -1)
        big = jnp.asarray(jnp.inf, dtype)

        # ADMM iterates kept as extra polish starts (POLISH_STARTS before the ramp's end)
        cuts = jnp.asarray([i for i in _start_iterations(self.config.iterations, POLISH_STARTS)
                            if i < self.config.iterations] if polish else [], jnp.int32)

        def cond(carry):
            _, _, k, _, status, _ = carry
            return (status < 0) & (k < max_iterations)

        def body(carry):
            c, y, k, _, _, snaps = carry
            s = self.penalty_factor(k, init.ramp, dtype)
            c1, y1, _ = self._iterate(prob, c, y, s)
            snaps = jnp.where((k + 1 == cuts)[:, None, None], c1[None], snaps)
            _, _, pos, vel, acc = self._blocks(c1)
            viol = self._violation(pos, vel, acc, prob).total
            step = jnp.linalg.norm(c1 - c) / jnp.maximum(1.0, jnp.linalg.norm(c1))
            done = (viol <= tol) & (step <= step_tol)
            stalled = (k + 1 >= init.ramp) & (step <= 1e-3 * step_tol) & (viol > tol)
            status = jnp.where(done, int(SolveStatus.CONVERGED),
                               jnp.where(stalled, int(SolveStatus.STALLED), -1)).astype(jnp.int32)
            return c1, y1, k + 1, step, status, snaps

        s0 = self.penalty_factor(init.iteration, init.ramp, dtype)
        snaps0 = jnp.zeros((cuts.shape[0],) + c0.shape, dtype) + c0[None]
        carry0 = (c0, self._pack(init.dual, prob, s0), init.iteration, big,
                  jnp.full((), -1, jnp.int32) + init.iteration * 0, snaps0)
        c, yc, k, step, status, snaps = jax.lax.while_loop(cond, body, carry0)
        y = self._unpack(yc)
        status = jnp.where(status < 0, int(SolveStatus.ITERATION_LIMIT), status).astype(jnp.int32)
        _, _, pos, vel, acc = self._blocks(c)
        lam_out = -yc.pull
        residual = self._violation(pos, vel, acc, prob)
        xi_out, polished = c.reshape(-1), jnp.asarray(False)
        if polish:
            # starts taken at the earlier checkpoints, or the final iterate where the loop
            # ended before one
            taken = (k >= cuts)[:, None]
            starts = jnp.concatenate([jnp.where(taken, snaps.reshape(len(cuts), -1), xi_out[None]), xi_out[None]])
            refined = self.polish(xi_star, scene, starts, tol=tol)
            xi_out, residual, polished = refined.xi, refined.residual, refined.polished
            status = jnp.where(residual.total <= tol, int(SolveStatus.CONVERGED), status).astype(jnp.int32)
        return SolveResult(xi=xi_out, lam=lam_out.reshape(-1), dual=y, residual=residual, iterations=k,
                           status=status, step=step, polished=polished)

    def run_polished(self, xi_star, scene: Scene, *, starts=POLISH_STARTS, iterations: int | None = None,
                     tol: float | None = None, **polish_kwargs) -> tuple[PolishResult, ProjectionState]:
        """``run`` (the fixed iterations, one penalty ramp), then ``polish`` from the ADMM
        iterates at the ramp fractions ``starts`` (default ``POLISH_STARTS``; 1.0 is the
        final iterate), keeping the best answer. Returns (the polished result, the ADMM
        run's final state). compare's default solver; float64 recommended."""
        xi_star = self._float(xi_star)
        num_iter = self.config.iterations if iterations is None else int(iterations)
        state = self.init(xi_star, scene, ramp=num_iter)
        done, points, out = 0, [], None
        for k in _start_iterations(num_iter, starts) or (0,):
            out = self.run(xi_star, scene, iterations=k - done, state=state)
            state, done = out.state, k
            points.append(out.xi)
        if done < num_iter:
            out = self.run(xi_star, scene, iterations=num_iter - done, state=state)
        return self.polish(xi_star, scene, jnp.stack(points), tol=tol, **polish_kwargs), out

    # ---------------------------------------------------------------- polish
    def _half_planes(self, z, prob: _Problem, frame):
        """Every constraint as a half-plane G z <= h at the reduced point z = [z_x, z_y].

        Obstacles: the tangent of the ellipse at the radial projection of the point onto its
        boundary (inside the feasible exterior, since the ellipse is convex); speed and
        acceleration bounds: the tangent of the circle at the radially scaled point (an outer
        approximation that re-linearisation tightens); lanes: exact. Unused obstacle slots
        get G = 0, h = 1. Rows are scaled to unit normals (metres, m/s, m/s^2)."""
        cfg = self.config
        (Bx, By), (Dx, Dy), (Ex, Ey), (x0, y0, vx0, vy0, ax0, ay0) = frame
        rx = Bx.shape[1]
        zx, zy = z[:rx], z[rx:]
        x, y = x0 + Bx @ zx, y0 + By @ zy
        vx, vy = vx0 + Dx @ zx, vy0 + Dy @ zy
        ax, ay = ax0 + Ex @ zx, ay0 + Ey @ zy
        a, b = cfg.ellipse_a, cfg.ellipse_b
        u, v = (x - prob.obs_x) / a, (y - prob.obs_y) / b  # (K, num)
        ok, inv_r = safe_inverse_norm(u, v)
        u, v = jnp.where(ok, u * inv_r, 1.0), jnp.where(ok, v * inv_r, 0.0)  # on the unit circle
        ex, ey = prob.obs_x + a * u, prob.obs_y + b * v  # boundary point
        nx, ny = u / a, v / b  # outward normal there
        inv_n = jax.lax.rsqrt(nx * nx + ny * ny)
        nx, ny = nx * inv_n, ny * inv_n
        active = prob.mask > 0
        # n . p >= n . e  <=>  -n_x Bx z_x - n_y By z_y <= n_x x0 + n_y y0 - n . e
        G_obs = jnp.concatenate([-nx[..., None] * Bx[None], -ny[..., None] * By[None]], axis=-1)
        h_obs = nx * x0[None] + ny * y0[None] - (nx * ex + ny * ey)
        G_obs = jnp.where(active[..., None], G_obs, 0.0).reshape(-1, z.shape[0])
        h_obs = jnp.where(active, h_obs, 1.0).reshape(-1)

        def circle(px, py, DX, DY, px0, py0, radius, outer=True):
            okc, inv = safe_inverse_norm(px, py)
            ux, uy = jnp.where(okc, px * inv, 1.0), jnp.where(okc, py * inv, 0.0)
            sign = 1.0 if outer else -1.0  # u . p <= radius (upper bound) or -u . p <= -radius
            G = sign * jnp.concatenate([ux[:, None] * DX, uy[:, None] * DY], axis=1)
            h = sign * (radius - ux * px0 - uy * py0)
            return G, h

        blocks = [(G_obs, h_obs), circle(vx, vy, Dx, Dy, vx0, vy0, cfg.v_max),
                  circle(ax, ay, Ex, Ey, ax0, ay0, cfg.a_max)]
        if cfg.v_min > 0:
            blocks.append(circle(vx, vy, Dx, Dy, vx0, vy0, cfg.v_min, outer=False))
        zeros = jnp.zeros_like(Bx)
        blocks.append((jnp.concatenate([zeros, By], axis=1), prob.lanes[1] - y0))
        blocks.append((jnp.concatenate([zeros, -By], axis=1), y0 - prob.lanes[0]))
        return jnp.concatenate([g for g, _ in blocks]), jnp.concatenate([h for _, h in blocks])

    def polish(self, xi_star, scene: Scene, xi, *, steps: int = 16, qp_iterations: int = 40,
               elastic_penalty: float = 1e6, tol: float | None = None, return_multipliers: bool = False):
        """Refine a projection answer xi (2n,) to a KKT point of the projection problem;
        xi (m, 2n) polishes each of m starts and returns the best answer (``best_start``):
        ``start`` in the result says which row it came from.

        One start, ``_polish_start``:

        Sequential convex programming: each of ``steps`` steps replaces every constraint by
        a half-plane at the current point (``_half_planes``) and solves the resulting QP in
        the null space of the boundary equalities exactly, by an interior-point method
        (diffproj/polish.py, ``qp_iterations`` Newton steps). Obstacle half-planes lie in
        the feasible set, so a feasible start stays collision-free and the objective does
        not increase; at a fixed point the QP's KKT conditions are those of the projection.
        Returns the best of the input and the iterates, ranked first by feasibility
        (c_res <= 1e-3 ``tol``, then <= ``tol``, default ``tolerances.projection_residual``,
        then the rest), then by recency (first tier), the lower objective (second) or the lower
        c_res (third).
        The strict first tier matters: a point that violates a bound by 1e-4 can have a lower
        objective than the KKT point, and must not win over it. Meant for float64 verification and for
        users who need an exact answer; the planners do not call it. With
        ``return_multipliers`` also returns the multipliers (m,) of the convex subproblem that
        produced xi, one per row of ``constraint_functions`` (zeros when xi is the input)."""
        kwargs = dict(steps=steps, qp_iterations=qp_iterations, elastic_penalty=elastic_penalty, tol=tol)
        xi = jnp.asarray(xi)
        if xi.ndim == 1:
            out, mult = self._polish_start(xi_star, scene, xi, **kwargs)
        elif xi.ndim == 2:
            outs, mults = jax.vmap(lambda c: self._polish_start(xi_star, scene, c, **kwargs))(xi)
            pick = best_start(outs, self._polish_tol(xi_star, tol))
            out = jax.tree_util.tree_map(lambda a: a[pick], outs)._replace(start=pick)
            mult = mults[pick]
        else:
            raise ValueError(f"polish: xi must have shape (2n,) or (m, 2n), got {xi.shape}")
        return (out, mult) if return_multipliers else out

    def _polish_tol(self, xi_star, tol):
        from .tolerances import tolerances_for

        return tolerances_for(self._float(xi_star).dtype).projection_residual if tol is None else float(tol)

    def _polish_start(self, xi_star, scene: Scene, xi, *, steps, qp_iterations, elastic_penalty, tol):
        """``polish`` from one start xi (2n,): (PolishResult, multipliers)."""

        xi_star = self._float(xi_star)
        dtype = xi_star.dtype
        tol = self._polish_tol(xi_star, tol)
        n = self.num_coefficients
        mats = self.matrices
        prob = self._problem(xi_star, scene)
        cast = functools.partial(jnp.asarray, dtype=dtype)
        N, xp = self.null_space_frame(xi_star, scene)
        rx = mats.NV_x.shape[2]
        N_x, N_y = N[:n, :rx], N[n:, rx:]  # orthonormal bases of null(A) per axis
        xp_x, xp_y = xp[:n], xp[n:]
        F = cast(mats.F)
        num = F.shape[0] // 3
        W, Wd, Wdd = F[:num], F[num:2 * num], F[2 * num:]
        frame = ((W @ N_x, W @ N_y), (Wd @ N_x, Wd @ N_y), (Wdd @ N_x, Wdd @ N_y),
                 (W @ xp_x, W @ xp_y, Wd @ xp_x, Wd @ xp_y, Wdd @ xp_x, Wdd @ xp_y))
        z_star = jnp.concatenate([N_x.T @ prob.anchor[0], N_y.T @ prob.anchor[1]])

        def lift(z):
            return jnp.concatenate([xp_x + N_x @ z[:rx], xp_y + N_y @ z[rx:]])

        def score(c):
            _, _, pos, vel, acc = self._blocks(c.reshape(2, n))
            res = self._violation(pos, vel, acc, prob)
            return res, 0.5 * jnp.sum((c - xi_star) ** 2)

        def tier(res):
            return polish_tier(res.total, tol)

        def better(res_a, obj_a, res_b, obj_b):
            ta, tb = tier(res_a), tier(res_b)
            # (a is the newer point) in tier 0 the newer iterate wins: the sequence converges
            # to the KKT point, and an earlier one that is 1e-7 infeasible may have a lower objective
            same = jnp.where(ta == 0, True, jnp.where(ta == 1, obj_a < obj_b, res_a.total < res_b.total))
            return (ta < tb) | ((ta == tb) & same)

        xi = jnp.asarray(xi, dtype).reshape(-1)
        res0, obj0 = score(xi)
        c = xi.reshape(2, n)
        z0 = jnp.concatenate([N_x.T @ (c[0] - xp_x), N_y.T @ (c[1] - xp_y)])

        K, num_s = prob.obs_x.shape
        r = z_star.shape[0]
        eye = jnp.eye(r, dtype=dtype)
        zero_x, zero_y = jnp.zeros((num_s, r - rx), dtype), jnp.zeros((num_s, rx), dtype)
        jac_v = jnp.stack([jnp.concatenate([frame[1][0], zero_x], 1), jnp.concatenate([zero_y, frame[1][1]], 1)], 1)
        jac_a = jnp.stack([jnp.concatenate([frame[2][0], zero_x], 1), jnp.concatenate([zero_y, frame[2][1]], 1)], 1)

        def curvature(z, mult):
            """sum_j lambda_j J_j^T Hess(||.||) J_j over the speed and acceleration rows: the
            Lagrangian's curvature from the (convex) norm bounds; obstacles add none here
            (their curvature is concave and the tangent half-planes already keep the step safe)."""
            C = jnp.zeros((r, r), dtype)
            offsets = frame[3]
            for jac, first, base in ((jac_v, K * num_s, offsets[2:4]), (jac_a, (K + 1) * num_s, offsets[4:6])):
                lam_j = mult[first:first + num_s]
                vec = jac @ z + jnp.stack(base, 1)  # (num, 2) speed or acceleration samples
                ok, inv = safe_inverse_norm(vec[:, 0], vec[:, 1])
                u = vec * inv[:, None]
                P = jnp.eye(2, dtype=dtype)[None] - u[:, :, None] * u[:, None, :]
                w = jnp.where(ok, lam_j * inv, 0.0)
                C = C + jnp.einsum("j,jai,jab,jbk->ik", w, jac, P, jac)
            return C

        def body(carry, k):
            z, mult, best = carry
            G, h = self._half_planes(z, prob, frame)
            H = eye + curvature(z, mult)
            sol = solve_inequality_qp(H, z - z_star - H @ z, G, h, z, penalty=elastic_penalty, iterations=qp_iterations)
            fine = jnp.all(jnp.isfinite(sol.z))
            z1 = jnp.where(fine, sol.z, z)
            mult1 = jnp.where(fine, sol.multiplier, 0.0)
            c1 = lift(z1)
            res1, obj1 = score(c1)
            take = better(res1, obj1, best[1], best[2])
            best = jax.tree_util.tree_map(lambda new, old: jnp.where(take, new, old),
                                          (c1, res1, obj1, jnp.asarray(True), k + 1, sol.gap, mult1), best)
            return (z1, mult1, best), None

        m_rows = (K + 2 + (1 if self.config.v_min > 0 else 0) + 2) * num_s
        best0 = (xi, res0, obj0, jnp.asarray(False), jnp.zeros((), jnp.int32), jnp.zeros((), dtype),
                 jnp.zeros(m_rows, dtype))
        (_, _, best), _ = jax.lax.scan(body, (z0, jnp.zeros(m_rows, dtype), best0),
                                       jnp.arange(steps, dtype=jnp.int32))
        c, res, obj, polished, k, gap, mult = best
        out = PolishResult(xi=c, residual=res, objective=obj, polished=polished, steps=k, qp_gap=gap,
                           start=jnp.zeros((), jnp.int32))
        return out, mult

    def null_space_frame(self, xi_star, scene: Scene):
        """(N (2n, r), x_p (2n,)): xi = x_p + N z satisfies the boundary equalities A xi = b
        for every z; N is orthonormal and block-diagonal (x, then y)."""
        xi_star = self._float(xi_star)
        dtype = xi_star.dtype
        mats = self.matrices
        prob = self._problem(xi_star, scene)
        N_x, N_y = jnp.asarray(mats.NV_x[0], dtype), jnp.asarray(mats.NV_y[0], dtype)
        n, rx, ry = N_x.shape[0], N_x.shape[1], N_y.shape[1]
        N = jnp.zeros((2 * n, rx + ry), dtype).at[:n, :rx].set(N_x).at[n:, rx:].set(N_y)
        xp = jnp.concatenate([jnp.asarray(mats.pinv_x, dtype) @ prob.b_x, jnp.asarray(mats.pinv_y, dtype) @ prob.b_y])
        return N, xp

    def constraint_functions(self, xi, scene: Scene, *, at=None):
        """Constraint values c (m,) <= 0 of coefficients xi (2n,), one per row of the polish
        (obstacle slot x sample, speed, acceleration, [minimum speed], lane upper, lane
        lower), each scaled like the polish's row so that its gradient at a boundary point is
        the row's unit normal: obstacles (1 - r) / ||grad r|| (r the normalised radius; the
        scale is frozen at ``at``, default xi), speed ||v|| - v_max, acceleration ||a|| - a_max,
        lanes y - upper and lower - y. Unused obstacle slots give -1. Smooth away from r = 0
        and zero speed or acceleration, so jax.hessian of a weighted sum is finite."""
        cfg = self.config
        xi = jnp.asarray(xi)
        at = xi if at is None else jnp.asarray(at, xi.dtype)
        prob = self._problem(xi, scene)
        tiny = 1e-12

        def parts(c):
            _, _, pos, vel, acc = self._blocks(c.reshape(2, -1))
            u = (pos[0][None] - prob.obs_x) / cfg.ellipse_a
            v = (pos[1][None] - prob.obs_y) / cfg.ellipse_b
            r = jnp.sqrt(jnp.maximum(u * u + v * v, tiny))
            grad_norm = jnp.sqrt(jnp.maximum((u / cfg.ellipse_a) ** 2 + (v / cfg.ellipse_b) ** 2, tiny)) / r
            return pos, vel, acc, r, grad_norm

        pos, vel, acc, r, _ = parts(xi)
        scale = jax.lax.stop_gradient(parts(at)[4])
        obstacle = jnp.where(prob.mask > 0, (1.0 - r) / scale, -1.0).reshape(-1)
        speed = jnp.sqrt(jnp.maximum(vel[0] ** 2 + vel[1] ** 2, tiny))
        accel = jnp.sqrt(jnp.maximum(acc[0] ** 2 + acc[1] ** 2, tiny))
        rows = [obstacle, speed - cfg.v_max, accel - cfg.a_max]
        if cfg.v_min > 0:
            rows.append(cfg.v_min - speed)
        rows += [pos[1] - prob.lanes[1], prob.lanes[0] - pos[1]]
        return jnp.concatenate(rows)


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


def _host_shards(batch: int) -> int:
    """How many host CPU devices ``project_batch`` splits a batch of this size across."""
    devices = jax.devices()
    if devices[0].platform != "cpu" or len(devices) < 2 or batch < 2 * len(devices):
        return 1
    return len(devices)


def project_batch(solver: ProjectionSolver, xi_star, scene: Scene, lam0=None, xi0=None,
                  iterations: int | None = None, dual0: Duals | None = None, *,
                  state: SolverState | None = None, ramp: int | None = None) -> ProjectionState:
    """Project a batch of anchors xi* (B, 2n) in one scene (lam0, xi0: (B, 2n); dual0
    batched Duals; or None). ``state`` continues a run as ``run(state=)`` does: a
    SolverState with xi and dual batched, and iteration and ramp either batched (B,) or
    scalars shared by the batch (then the penalty factor is one scalar per iteration, as in
    a fresh run, which XLA folds into the loop; batched counts cost a pass per iteration).
    ``ramp`` as in ``run``.
    With ``config.chunk_size`` > 0, larger batches are processed in chunks of that size
    (vmapped within a chunk, sequential across chunks), which bounds memory; on the 2-core
    development machine it was not faster, so it is off by default.

    With ``config.shard_batch`` and several host CPU devices (diffproj asks XLA for one per
    core, ``diffproj/_xla.py``), the batch is split across them (``jax.shard_map``; padded
    to a multiple by repeating its last sample), so that each core runs its part as one
    single-threaded program. The samples are independent, so the answers are those of the
    unsplit batch up to rounding: the per-device program is compiled for a smaller batch
    (``benchmarks/batch_split.py`` counts where the bits differ). jit, grad and vmap compose."""
    shared = None
    if state is not None and jnp.ndim(state.iteration) == 0:
        shared = (jnp.asarray(state.iteration, jnp.int32), jnp.asarray(state.ramp, jnp.int32))
        state = state._replace(iteration=None, ramp=None)
    args = (xi_star, lam0, xi0, dual0, state)
    size = xi_star.shape[0]
    shards = _host_shards(size) if solver.config.shard_batch else 1
    if shards == 1:
        return _project_unsplit(solver, scene, args, shared, iterations, ramp)
    pad = -size % shards
    if pad:
        args = jax.tree_util.tree_map(lambda a: jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)]), args)
    out = _split_projection(solver, iterations, ramp, shards)(args, shared, scene)
    return jax.tree_util.tree_map(lambda a: a[:size], out) if pad else out


@functools.lru_cache(maxsize=32)
def _split_projection(solver: ProjectionSolver, iterations: int | None, ramp: int | None, shards: int):
    """The jitted ``shard_map`` of the unsplit projection over ``shards`` host devices (cached,
    so that eager calls of ``project_batch`` compile once)."""
    mesh = Mesh(np.asarray(jax.devices()[:shards]), ("batch",))
    return jax.jit(jax.shard_map(lambda a, sh, sc: _project_unsplit(solver, sc, a, sh, iterations, ramp), mesh=mesh,
                                 in_specs=(PartitionSpec("batch"), PartitionSpec(), PartitionSpec()),
                                 out_specs=PartitionSpec("batch")))


def _project_unsplit(solver: ProjectionSolver, scene: Scene, args, shared, iterations, ramp):
    """project_batch on one device: vmapped, or in chunks of ``config.chunk_size``;
    ``shared`` None or the (iteration, ramp) scalars of a batched state."""
    def one(a, sh):
        x, l0, x0, d0, st = a
        if sh is not None:
            st = st._replace(iteration=sh[0], ramp=sh[1])
        return solver.run(x, scene, l0, x0, iterations, d0, state=st, ramp=ramp)

    chunk = solver.config.chunk_size
    if chunk and args[0].shape[0] > chunk:
        return jax.lax.map(lambda a: one(a, shared), args, batch_size=chunk)
    return jax.vmap(one, in_axes=(0, None))(args, shared)
