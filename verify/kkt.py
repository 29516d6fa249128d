"""KKT checks for the behavioural QP and the projection problem (NumPy, float64).

Everything here is evaluated from the problem's *definitions* (``verify.judge``: the
Bernstein basis from its formula, the QP's cost and boundary rows written out, the
constant-velocity obstacles), never from diffproj's matrices or a solver's internals, so
the same functions judge the JAX answers and the references.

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

import numpy as np
import scipy.linalg
import scipy.optimize

from diffproj.config import BasisConfig, BehaviourConfig, ProjectionConfig
from verify.judge import GROUPS, ConstraintValues, constraint_values, equality_matrix, equality_rhs, qp_cost_matrices  # noqa: F401

__all__ = ["GROUPS", "ConstraintValues", "projection_constraints", "projection_kkt_residual", "qp_kkt_residual"]


# ------------------------------------------------------------------------ behavioural QP
def qp_kkt_residual(xi, nu, p, ego, *, basis_config: BasisConfig = BasisConfig(),
                    behaviour_config: BehaviourConfig = BehaviourConfig()) -> dict:
    """Scaled KKT residuals of a QP answer xi (22,), nu (7,) for input p (8,), ego (4,).

    Q, L and A are the QP's cost and boundary rows expanded from their definitions
    (``verify.judge.qp_cost_matrices``, ``equality_matrix``), not diffproj's matrices.
    stationarity = ||Q xi + q + A^T nu|| / max(||Q||_2 ||xi|| + ||q||, 1): gradient of the
        Lagrangian relative to the size of its terms, absolute where they are below 1 (an
        input of 2e-39 m, which float32 flushes to zero, is then not a relative error of 1);
        0 for an exact solution; measured <= 5e-17 for the JAX float64 solution, <= 2e-8 for
        float32.
    primal = ||A xi - b|| / max(1, ||b||): equality defect relative to b (m, m/s, m/s^2).
    Inputs of any float dtype are evaluated in float64.
    """
    Q, L = qp_cost_matrices(basis_config, behaviour_config)
    A = equality_matrix(basis_config, behaviour_config)
    xi = np.asarray(xi, dtype=np.float64).reshape(-1)
    nu = np.asarray(nu, dtype=np.float64).reshape(-1)
    q = L @ np.asarray(p, dtype=np.float64)
    b = equality_rhs(ego, behaviour_config)
    grad = Q @ xi + q + A.T @ nu
    scale = max(np.linalg.norm(Q, 2) * np.linalg.norm(xi) + np.linalg.norm(q), 1.0)
    return {
        "stationarity": float(np.linalg.norm(grad) / scale),
        "primal": float(np.linalg.norm(A @ xi - b) / max(1.0, np.linalg.norm(b))),
    }


# ------------------------------------------------------------------------ projection
def projection_constraints(xi, scene, config: ProjectionConfig = ProjectionConfig(), *,
                           basis_config: BasisConfig = BasisConfig(),
                           behaviour_config: BehaviourConfig = BehaviourConfig()) -> ConstraintValues:
    """All projection constraints of xi (22,) in ``scene`` (obstacles with mask == 1), with
    their Jacobians and the boundary defect: ``verify.judge.constraint_values``."""
    return constraint_values(xi, scene, config, basis_config=basis_config, behaviour_config=behaviour_config)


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
    xi = np.asarray(xi, dtype=np.float64).reshape(-1)
    grad = xi - np.asarray(xi_star, dtype=np.float64).reshape(-1)
    b = equality_rhs(scene.ego, behaviour_config)
    A = equality_matrix(basis_config, behaviour_config)
    cv = projection_constraints(xi, scene, config, basis_config=basis_config, behaviour_config=behaviour_config)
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
