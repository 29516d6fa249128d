"""Accurate dense solves for the one-off factorisations (float64 with refinement)."""

from __future__ import annotations

import numpy as np
import scipy.linalg


def kkt_matrix(H: np.ndarray, A: np.ndarray) -> np.ndarray:
    """[[H, A^T], [A, 0]] for an equality-constrained quadratic program."""
    m = A.shape[0]
    return np.block([[H, A.T], [A, np.zeros((m, m))]])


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
