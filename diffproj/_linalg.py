"""Accurate dense solves for the one-off factorisations (float64 with refinement)."""

from __future__ import annotations

import numpy as np
import scipy.linalg


def kkt_matrix(H: np.ndarray, A: np.ndarray) -> np.ndarray:
    """[[H, A^T], [A, 0]] for an equality-constrained quadratic program."""
    m = A.shape[0]
    return np.block([[H, A.T], [A, np.zeros((m, m))]])


def equality_qp_maps(H: np.ndarray, A: np.ndarray, G: np.ndarray):
    """Solution maps of min_c 1/2 c^T H c - c^T G s  s.t.  A c = b, for any s and b.

    H (n, n), A (me, n), G (n, k). The KKT system [[H, A^T], [A, 0]] [c; nu] = [G s; b] is
    solved once for all right-hand sides (``refined_solve``); returns (C_s (n, k), C_b (n, me),
    N_s (me, k), N_b (me, me)) with c = C_s s + C_b b and nu = N_s s + N_b b.
    """
    n, k, me = H.shape[0], G.shape[1], A.shape[0]
    rhs = np.zeros((n + me, k + me))
    rhs[:n, :k] = G
    rhs[n:, k:] = np.eye(me)
    X = refined_solve(kkt_matrix(H, A), rhs)
    return X[:n, :k], X[:n, k:], X[n:, :k], X[n:, k:]


def refined_solve(K: np.ndarray, R: np.ndarray, steps: int = 3) -> np.ndarray:
    """Solve K X = R by LU in float64, refined with residuals in extended precision.

    The KKT matrices here have condition numbers up to ~1e8, so a plain inverse loses about
    8 digits; refinement with long-double residuals recovers most of them. Done once per
    configuration, never inside the solver loop.
    """
    lu = scipy.linalg.lu_factor(K)
    X = scipy.linalg.lu_solve(lu, R)
    K_ext = K.astype(np.longdouble)
    R_ext = R.astype(np.longdouble)
    for _ in range(steps):
        residual = (R_ext - K_ext @ X.astype(np.longdouble)).astype(np.float64)
        X = X + scipy.linalg.lu_solve(lu, residual)
    return X
