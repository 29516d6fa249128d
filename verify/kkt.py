"""KKT checks for the behavioural QP and the projection problem (NumPy, float64).

Everything here is evaluated from the problem *data* (basis, Q, L, A, scene), never from
a solver's internals, so the same functions judge the JAX answers and the references.

Projection problem (paper Table I), written as g(xi) <= 0:

    obstacle      1 - (x - x_o)^2 / a^2 - (y - y_o)^2 / b^2     (k, num)  dimensionless
    speed_max     ||(xd, yd)|| - v_max                           (num,)    m/s
    speed_min     v_min - ||(xd, yd)||  (only when v_min > 0)    (num,)    m/s
    acceleration  ||(xdd, ydd)|| - a_max                         (num,)    m/s^2
    lane_upper    y - upper                                      (num,)    m
    lane_lower    lower - y                                      (num,)    m

with x = W c_x, xd = Wd c_x, ... and obstacle centres at constant velocity.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import scipy.linalg
import scipy.optimize

from diffproj.basis import make_basis
from diffproj.config import BasisConfig, BehaviourConfig, ProjectionConfig
from diffproj.qp import qp_matrices
from verify.common import equality_rhs_np, obstacle_trajectories

GROUPS = ("obstacle", "speed_max", "speed_min", "acceleration", "lane_upper", "lane_lower")
_TINY = np.finfo(np.float64).tiny
# Below this norm (m/s or m/s^2) a velocity/acceleration has no direction; the Jacobian of
# its norm then uses the +x direction, as diffproj.constraints does.
_TINY_NORM = 1e-6


# ------------------------------------------------------------------------ behavioural QP
def qp_kkt_residual(xi, nu, p, ego, *, basis_config: BasisConfig = BasisConfig(),
                    behaviour_config: BehaviourConfig = BehaviourConfig()) -> dict:
    """Scaled KKT residuals of a QP answer xi (22,), nu (7,) for input p (8,), ego (4,).

    stationarity = ||Q xi + q + A^T nu|| / (||Q||_2 ||xi|| + ||q|| + tiny): gradient of the
        Lagrangian relative to the size of its terms (0 for an exact solution; measured
        <= 5e-17 for the JAX float64 solution, <= 2e-8 for float32).
    primal = ||A xi - b|| / max(1, ||b||): equality defect relative to b (m, m/s, m/s^2).
    Inputs of any float dtype are evaluated in float64.
    """
    mats = qp_matrices(basis_config, behaviour_config)
    xi = np.asarray(xi, dtype=np.float64).reshape(-1)
    nu = np.asarray(nu, dtype=np.float64).reshape(-1)
    q = mats.L @ np.asarray(p, dtype=np.float64)
    b = equality_rhs_np(ego, behaviour_config)
    grad = mats.Q @ xi + q + mats.A.T @ nu
    scale = np.linalg.norm(mats.Q, 2) * np.linalg.norm(xi) + np.linalg.norm(q) + _TINY
    return {
        "stationarity": float(np.linalg.norm(grad) / scale),
        "primal": float(np.linalg.norm(mats.A @ xi - b) / max(1.0, np.linalg.norm(b))),
    }


# ------------------------------------------------------------------------ projection
class ConstraintValues(NamedTuple):
    """Constraint values g (<= 0 is feasible) per group and their Jacobians w.r.t. xi.

    obstacle (k, num); speed_max, acceleration, lane_upper, lane_lower (num,);
    speed_min (num,) when v_min > 0, else (0,). ``jacobians[name]`` has shape
    ``value.shape + (22,)``. Units are those of the module docstring.
    """

    obstacle: np.ndarray
    speed_max: np.ndarray
    speed_min: np.ndarray
    acceleration: np.ndarray
    lane_upper: np.ndarray
    lane_lower: np.ndarray
    jacobians: dict

    @property
    def max_violation(self) -> float:
        """max over all rows of max(g, 0), in each row's own unit (0 when feasible)."""
        g = self.stacked()[0]
        return float(np.max(np.maximum(g, 0.0))) if g.size else 0.0

    def stacked(self) -> tuple[np.ndarray, np.ndarray, list]:
        """(g (M,), J (M, 22), labels [(group, index tuple)] ) over all rows, in GROUPS order."""
        gs, js, labels = [], [], []
        for name in GROUPS:
            val = getattr(self, name)
            if val.size == 0:
                continue
            gs.append(val.reshape(-1))
            js.append(self.jacobians[name].reshape(val.size, -1))
            labels += [(name, idx) for idx in np.ndindex(val.shape)]
        if not gs:
            return np.zeros(0), np.zeros((0, 0)), []
        return np.concatenate(gs), np.concatenate(js), labels


def _norm_and_jac(u, v, Wm):
    """||(u, v)|| (num,) and its Jacobian (num, 2n) for u = Wm c_x, v = Wm c_y."""
    s = np.hypot(u, v)
    ok = s > _TINY_NORM
    cu = np.where(ok, u / np.where(ok, s, 1.0), 1.0)
    cv = np.where(ok, v / np.where(ok, s, 1.0), 0.0)
    return s, np.concatenate([cu[:, None] * Wm, cv[:, None] * Wm], axis=1)


def projection_constraints(xi, scene, config: ProjectionConfig = ProjectionConfig(), *,
                           basis_config: BasisConfig = BasisConfig()) -> ConstraintValues:
    """All projection constraints of xi (22,) in ``scene`` (obstacles with mask == 1)."""
    basis = make_basis(basis_config)
    n = basis.num_coefficients
    W, Wd, Wdd = basis.W, basis.Wd, basis.Wdd
    xi = np.asarray(xi, dtype=np.float64).reshape(-1)
    cx, cy = xi[:n], xi[n:]
    x, y = W @ cx, W @ cy
    zeros = np.zeros_like(W)

    ox, oy = obstacle_trajectories(scene, basis.t)  # (k, num)
    a2, b2 = config.ellipse_a**2, config.ellipse_b**2
    dx, dy = x[None, :] - ox, y[None, :] - oy
    g_obs = 1.0 - dx**2 / a2 - dy**2 / b2
    j_obs = np.concatenate([(-2.0 * dx / a2)[..., None] * W[None], (-2.0 * dy / b2)[..., None] * W[None]],
                           axis=-1)

    speed, j_speed = _norm_and_jac(Wd @ cx, Wd @ cy, Wd)
    acc, j_acc = _norm_and_jac(Wdd @ cx, Wdd @ cy, Wdd)
    if config.v_min > 0:
        g_vmin, j_vmin = config.v_min - speed, -j_speed
    else:
        g_vmin, j_vmin = np.zeros(0), np.zeros((0, 2 * n))
    lower, upper = (float(v) for v in np.asarray(scene.lanes, dtype=np.float64))
    j_up = np.concatenate([zeros, W], axis=1)
    return ConstraintValues(
        obstacle=g_obs, speed_max=speed - config.v_max, speed_min=g_vmin,
        acceleration=acc - config.a_max, lane_upper=y - upper, lane_lower=lower - y,
        jacobians={"obstacle": j_obs, "speed_max": j_speed, "speed_min": j_vmin,
                   "acceleration": j_acc, "lane_upper": j_up, "lane_lower": -j_up},
    )


def projection_kkt_residual(xi, xi_star, scene, config: ProjectionConfig = ProjectionConfig(), *,
                            active_tol: float = 1e-3,
                            basis_config: BasisConfig = BasisConfig(),
                            behaviour_config: BehaviourConfig = BehaviourConfig()) -> dict:
    """How far xi (22,) is from a KKT point of the projection of xi* (22,) in ``scene``.

    Multipliers are *estimated*, not taken from a solver: over the near-active rows
    (g_i >= -active_tol, in each row's unit) mu >= 0 solves the non-negative least squares
    min ||(xi - xi*) + J^T mu + A^T nu|| with nu free (nu is eliminated exactly by working
    in the null space of A, then recovered by least squares). With s = max(1, ||xi - xi*||)
    (m, the size of the objective's gradient):

    stationarity: ||(xi - xi*) + J^T mu + A^T nu|| / s. ~0 at a KKT point; ~1 means the
        constraints cannot explain the gradient at all (xi could move closer to xi*).
    primal: max(max_i max(g_i, 0), ||A xi - b|| / max(1, ||b||)): worst violation.
    complementarity: max_i mu_i |g_i| / s over the estimated multipliers (m): weight put
        on rows that are near-active but not exactly active (or violated).
    dual: (||r(mu >= 0)|| - ||r(mu free)||) / s >= 0: how much of the stationarity residual
        is due to the sign condition. Large dual with small free residual: the point is
        stationary only with wrong-signed multipliers (a saddle or maximum, not a local
        minimum of the projection).
    Also returned: num_active (rows used), mu (M,) per stacked row (0 off the active set),
    nu (7,).
    """
    mats = qp_matrices(basis_config, behaviour_config)
    xi = np.asarray(xi, dtype=np.float64).reshape(-1)
    grad = xi - np.asarray(xi_star, dtype=np.float64).reshape(-1)
    b = equality_rhs_np(scene.ego, behaviour_config)
    A = np.asarray(mats.A)
    cv = projection_constraints(xi, scene, config, basis_config=basis_config)
    g, J, _ = cv.stacked()
    if J.size == 0:
        J = np.zeros((0, xi.size))
    active = np.flatnonzero(g >= -active_tol)
    Ja = J[active]  # (na, 22)
    N = scipy.linalg.null_space(A)  # (22, 22 - rank A), orthonormal
    rhs = -(N.T @ grad)
    mu_full = np.zeros(g.size)
    if active.size:
        M = N.T @ Ja.T  # (nz, na)
        col = np.linalg.norm(M, axis=0)
        col = np.where(col > 0, col, 1.0)  # scale columns for NNLS, undo afterwards
        z, _ = scipy.optimize.nnls(M / col, rhs, maxiter=50 * max(1, active.size))
        mu = z / col
        z_free = np.linalg.lstsq(M / col, rhs, rcond=None)[0]
        r_free = np.linalg.norm(M @ (z_free / col) - rhs)
        mu_full[active] = mu
    else:
        mu = np.zeros(0)
        r_free = np.linalg.norm(rhs)
    partial = grad + Ja.T @ mu
    nu = np.linalg.lstsq(A.T, -partial, rcond=None)[0]
    r = partial + A.T @ nu
    s = max(1.0, float(np.linalg.norm(grad)))
    primal_eq = np.linalg.norm(A @ xi - b) / max(1.0, np.linalg.norm(b))
    return {
        "stationarity": float(np.linalg.norm(r) / s),
        "primal": float(max(cv.max_violation, primal_eq)),
        "complementarity": float(np.max(mu * np.abs(g[active])) / s) if active.size else 0.0,
        "dual": float(max(0.0, np.linalg.norm(r) - r_free) / s),
        "num_active": int(active.size),
        "mu": mu_full,
        "nu": nu,
    }
