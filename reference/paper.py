"""The paper's original projection iteration (IROS 2023, eq. 9-11 and the appendix),
written from its equations for use as a ``reference.compare --solver paper`` plug-in.

Alternating minimisation of the augmented Lagrangian

    L = 1/2 ||xi - xi*||^2 - lam^T xi + sum_b rho_b / 2 ||F_b xi - e_b||^2,   A xi = b(ego)

with the multiplier ``lam`` kept in coefficient space. Blocks b and their closed-form
projections e_b = Pi_b(F_b xi) of the current iterate (w_c = x - x_o, w_s = y - y_o):

* obstacle i (F = W on both axes): alpha = angle of (a w_s, b w_c), computed algebraically
  as (cos, sin) = (b w_c, a w_s) / |(b w_c, a w_s)| (no atan2; (1, 0) when the ego sits on
  the obstacle centre); d = max(1, (a w_c cos + b w_s sin) / (a^2 cos^2 + b^2 sin^2));
  e = (x_o + a d cos, y_o + b d sin);
* velocity (F = Wd): direction of (xd, yd), d_v = clip(|v|, v_min, v_max);
* acceleration (F = Wdd): direction of (xdd, ydd), d_a = clip(|a|, 0, a_max);
* lanes (y only, G = [W; -W], bounds [ub; -lb]): e = min(bound, G xi), i.e. the slack
  s = max(0, bound - G xi) of the paper with the sign that makes it a projection.

One iteration: e from xi^k; lam^{k+1} = lam^k - sum_b rho_b F_b^T (F_b xi^k - e_b) (the
sign under which lam accumulates the pull of the violated constraints);
xi^{k+1} = argmin L(., lam^{k+1}, e) s.t. A xi = b, an affine map of a KKT matrix that is
factorised once per number of active obstacles (float64). Fixed rho (the config's
rho_* values; ``rho_growth`` is not used), anchor = the QP output xi*, one ellipse size
(the config's), masked obstacle slots ignored. Basis and equality constraints are the
project's (``diffproj.basis``, ``diffproj.qp``). NumPy float64 throughout.

Known property (README, docs/convergence.md): every feasible trajectory is a fixed point
of this iteration, so it stops at *a* feasible point, not the projection.
"""

from __future__ import annotations

import functools

import numpy as np
import scipy.linalg

from diffproj.basis import make_basis
from diffproj.config import BasisConfig, BehaviourConfig, ProjectionConfig
from diffproj.qp import qp_matrices

from verify.common import equality_rhs_np, obstacle_trajectories


def _unit(u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(cos, sin, norm) of the vectors (u, v); direction (1, 0) where the norm is 0."""
    norm = np.hypot(u, v)
    safe = np.where(norm > 0, norm, 1.0)
    return np.where(norm > 0, u / safe, 1.0), np.where(norm > 0, v / safe, 0.0), norm


@functools.lru_cache(maxsize=64)
def _factor(k: int, config: ProjectionConfig, basis_config: BasisConfig, behaviour_config: BehaviourConfig):
    """LU factors of the two KKT matrices [[w I + sum rho F^T F, A^T], [A, 0]] (x, y)."""
    basis = make_basis(basis_config)
    mats = qp_matrices(basis_config, behaviour_config)
    n, mx = basis.num_coefficients, mats.num_eq_x
    W, Wd, Wdd = basis.W, basis.Wd, basis.Wdd
    c = config
    common = (c.admm.rho_anchor * np.eye(n) + k * c.admm.rho_obstacle * W.T @ W + c.admm.rho_velocity * Wd.T @ Wd
              + c.admm.rho_acceleration * Wdd.T @ Wdd)
    hx = common
    hy = common + 2.0 * c.admm.rho_lane * W.T @ W  # rows W (upper) and -W (lower)
    out = []
    for H, A in ((hx, mats.A[:mx, :n]), (hy, mats.A[mx:, n:])):
        me = A.shape[0]
        K = np.block([[H, A.T], [A, np.zeros((me, me))]])
        out.append((scipy.linalg.lu_factor(K), me))
    return tuple(out)


def paper_projection(xi_star, scene, iterations: int, config: ProjectionConfig = ProjectionConfig(), *,
                     basis_config: BasisConfig = BasisConfig(),
                     behaviour_config: BehaviourConfig = BehaviourConfig()) -> np.ndarray:
    """xi (B, 22) after ``iterations`` steps of the paper's iteration from xi^0 = xi*
    (B, 22), lam^0 = 0, in one scene. float64."""
    xi_star = np.asarray(xi_star, np.float64)
    basis = make_basis(basis_config)
    n = basis.num_coefficients
    W, Wd, Wdd = basis.W, basis.Wd, basis.Wdd
    c = config
    ox, oy = obstacle_trajectories(scene, basis.t)  # (k, num)
    k = ox.shape[0]
    (lu_x, mex), (lu_y, mey) = _factor(k, config, basis_config, behaviour_config)
    b = equality_rhs_np(scene.ego, behaviour_config)
    bx, by = b[:mex], b[mex:]
    lower, upper = (float(v) for v in np.asarray(scene.lanes, np.float64))
    anchor_x, anchor_y = xi_star[:, :n], xi_star[:, n:]
    cx, cy = anchor_x.copy(), anchor_y.copy()
    lam_x, lam_y = np.zeros_like(cx), np.zeros_like(cy)
    a_e, b_e = c.problem.ellipse_a, c.problem.ellipse_b
    for _ in range(int(iterations)):
        x, y = cx @ W.T, cy @ W.T  # (B, num)
        xd, yd = cx @ Wd.T, cy @ Wd.T
        xdd, ydd = cx @ Wdd.T, cy @ Wdd.T
        # obstacles (B, k, num)
        wc, ws = x[:, None, :] - ox[None], y[:, None, :] - oy[None]
        cos_o, sin_o, _ = _unit(b_e * wc, a_e * ws)
        d_o = np.maximum(1.0, (a_e * wc * cos_o + b_e * ws * sin_o) / (a_e**2 * cos_o**2 + b_e**2 * sin_o**2))
        e_ox, e_oy = ox[None] + a_e * d_o * cos_o, oy[None] + b_e * d_o * sin_o
        cos_v, sin_v, speed = _unit(xd, yd)
        d_v = np.clip(speed, c.problem.v_min, c.problem.v_max)
        cos_a, sin_a, accel = _unit(xdd, ydd)
        d_a = np.clip(accel, 0.0, c.problem.a_max)
        e_vx, e_vy, e_ax, e_ay = d_v * cos_v, d_v * sin_v, d_a * cos_a, d_a * sin_a
        e_up, e_low = np.minimum(upper, y), np.minimum(-lower, -y)
        # multiplier: lam <- lam - sum_b rho_b F_b^T (F_b xi - e_b)
        r_x = (c.admm.rho_obstacle * np.sum(x[:, None, :] - e_ox, axis=1) @ W
               + c.admm.rho_velocity * (xd - e_vx) @ Wd + c.admm.rho_acceleration * (xdd - e_ax) @ Wdd)
        r_y = (c.admm.rho_obstacle * np.sum(y[:, None, :] - e_oy, axis=1) @ W
               + c.admm.rho_velocity * (yd - e_vy) @ Wd + c.admm.rho_acceleration * (ydd - e_ay) @ Wdd
               + c.admm.rho_lane * ((y - e_up) @ W - (-y - e_low) @ W))
        lam_x, lam_y = lam_x - r_x, lam_y - r_y
        # xi step: (w I + sum rho F^T F) xi + A^T nu = w xi* + lam + sum rho F^T e
        t_x = (c.admm.rho_obstacle * np.sum(e_ox, axis=1) @ W + c.admm.rho_velocity * e_vx @ Wd
               + c.admm.rho_acceleration * e_ax @ Wdd)
        t_y = (c.admm.rho_obstacle * np.sum(e_oy, axis=1) @ W + c.admm.rho_velocity * e_vy @ Wd
               + c.admm.rho_acceleration * e_ay @ Wdd + c.admm.rho_lane * (e_up @ W - e_low @ W))
        rhs_x = np.concatenate([c.admm.rho_anchor * anchor_x + lam_x + t_x, np.broadcast_to(bx, (cx.shape[0], mex))], 1)
        rhs_y = np.concatenate([c.admm.rho_anchor * anchor_y + lam_y + t_y, np.broadcast_to(by, (cy.shape[0], mey))], 1)
        cx = scipy.linalg.lu_solve(lu_x, rhs_x.T).T[:, :n]
        cy = scipy.linalg.lu_solve(lu_y, rhs_y.T).T[:, :n]
    return np.concatenate([cx, cy], axis=1)
