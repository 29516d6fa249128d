"""Numerical tolerances, per dtype, in one place. Tests, verify/ and reference.compare read these.

Each value says what it bounds and why it is that size. Positions are in metres, speeds
in m/s; "relative" means divided by max(1, norm of the reference quantity).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class Tolerances(NamedTuple):
    # Behavioural QP: scaled KKT residual ||Q xi + q + A^T nu|| / (||Q|| ||xi|| + ||q||) and
    # ||A xi - b|| / max(1, ||b||). float64: the solution map is built by LU with
    # extended-precision refinement, so only the final product's rounding remains.
    qp_kkt: float
    # QP solution against an independent float64 solve, relative max-norm on xi.
    qp_solution: float
    # Projection: max |xi_32 - xi_64| / max(1, |xi_64|) after the same iterations. The float32
    # run follows a slightly different path through a non-convex problem; the correction
    # form keeps this at the level of float32 rounding amplified by the iteration.
    projection_dtype_agreement: float
    # Residual c_res regarded as "converged" for a feasible scene after enough iterations.
    projection_residual: float
    # Relative error of jax.grad against central finite differences.
    gradient: float
    # ProjectionSolver.solve stops when, besides c_res <= projection_residual, the last step
    # ||xi_k - xi_{k-1}|| / max(1, ||xi_k||) is at most this (the iterate has settled).
    projection_step: float
    # Implicit gradient of the polished projection (diffproj/implicit.py) against central
    # finite differences of the re-polished map, relative to max(1, |fd|), on converged
    # problems. float64: measured <= 2.2e-7 (tests/test_implicit.py).
    implicit_gradient: float


TOLERANCES: dict[str, Tolerances] = {
    "float64": Tolerances(
        qp_kkt=1e-10,
        qp_solution=1e-7,
        projection_dtype_agreement=0.0,  # not used: float64 is the reference
        projection_residual=1e-3,
        gradient=1e-5,
        projection_step=1e-6,
        implicit_gradient=1e-5,
    ),
    "float32": Tolerances(
        qp_kkt=1e-5,  # ~100 x float32 epsilon: rounding of two small matrix products
        qp_solution=1e-5,
        projection_dtype_agreement=1e-3,  # relative; measured in tests/test_projection.py
        projection_residual=1e-2,
        gradient=1e-2,
        projection_step=1e-4,
        implicit_gradient=1e-2,  # the goal; reached on 3 of 6 anchors (tests/test_implicit.py)
    ),
}


def tolerances_for(dtype) -> Tolerances:
    """Tolerances for a NumPy/JAX dtype or its name ('float32' or 'float64')."""
    name = np.dtype(dtype).name
    if name not in TOLERANCES:
        raise ValueError(f"no tolerances defined for dtype {name!r}; use float32 or float64")
    return TOLERANCES[name]
