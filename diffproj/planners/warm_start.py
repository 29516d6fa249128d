"""Carry a plan over to the next planning step.

The previous plan, advanced by the policy interval dt and re-expressed around the ego's new
position, is fitted by least squares in the Bernstein basis subject to the new initial
conditions A xi = b(ego). Past the horizon the old plan is continued at its final velocity.
"""

from __future__ import annotations

import functools

import numpy as np

from .._linalg import equality_qp_maps
from ..basis import evaluate_axes, make_basis
from ..config import BasisConfig, BehaviourConfig
from ..qp import equality_rhs, qp_matrices


@functools.lru_cache(maxsize=8)
def _fit_maps(basis_config: BasisConfig, behaviour_config: BehaviourConfig):
    """Per axis: (map from sampled positions to c, map from b to c), float64."""
    basis = make_basis(basis_config)
    mats = qp_matrices(basis_config, behaviour_config)
    n = basis.num_coefficients
    nx = mats.num_eq_x
    W = basis.W
    H = 2.0 * W.T @ W + 1e-9 * np.eye(n)
    maps = []
    for rows in (slice(0, nx), slice(nx, mats.A.shape[0])):
        A = mats.A[rows][:, :n] if rows.start == 0 else mats.A[rows][:, n:]
        C_xy, C_b, _, _ = equality_qp_maps(H, A, 2.0 * W.T)  # least squares ||W c - xy||^2
        maps.append((C_xy, C_b))
    return maps


def fit_positions(xy, ego, basis_config: BasisConfig = BasisConfig(),
                  behaviour_config: BehaviourConfig = BehaviourConfig()) -> np.ndarray:
    """xi (2n,) closest (least squares) to positions ``xy`` (num, 2) at the basis samples,
    with the initial conditions of ``ego`` = [vx, vy, ax, ay] imposed exactly."""
    xy = np.asarray(xy, dtype=np.float64)
    b = np.asarray(equality_rhs(np.asarray(ego, dtype=np.float64), behaviour_config.terminal_lateral_velocity))
    (Px, Bx), (Py, By) = _fit_maps(basis_config, behaviour_config)
    nx = Bx.shape[1]
    return np.concatenate([Px @ xy[:, 0] + Bx @ b[:nx], Py @ xy[:, 1] + By @ b[nx:]])


def shift_plan(xi, dt: float, displacement, ego, basis_config: BasisConfig = BasisConfig(),
               behaviour_config: BehaviourConfig = BehaviourConfig()) -> np.ndarray:
    """The plan ``xi`` advanced by ``dt`` s, seen from an ego that moved by ``displacement`` (2,) m."""
    xi = np.asarray(xi, dtype=np.float64)
    basis = make_basis(basis_config)
    t = basis.t + dt
    inside = np.minimum(t, basis.horizon)
    b0, b1, _ = basis.evaluate(inside)
    e0, e1, _ = (m[0] for m in basis.evaluate(np.array([basis.horizon])))
    extra = np.maximum(t - basis.horizon, 0.0)
    (x0, y0), (x_end, y_end) = evaluate_axes(xi, b0), evaluate_axes(xi, e1)
    x = x0 + extra * x_end
    y = y0 + extra * y_end
    xy = np.stack([x, y], axis=1) - np.asarray(displacement, dtype=np.float64)[None, :]
    return fit_positions(xy, ego, basis_config, behaviour_config)
