"""Implicit differentiation of the projection at its KKT point.

``project_implicit(solver, xi_star, scene)`` returns the polished projection xi (2n,) of an
anchor xi* (2n,): ``iterations`` ADMM iterations, then ``diffproj.projection.polish.polish``. Its
reverse-mode derivative with respect to xi* is not unrolled through the iterations; it
is the derivative of the solution map at the KKT point, from the implicit function
theorem:

    with xi = x_p + N z (N an orthonormal basis of null(A), so A xi = b holds for every z),
    z solves  min 1/2 ||z - z*||^2  s.t.  c_i(z) <= 0,  z* = N^T xi*.
    At a KKT point with active rows C (their gradients) and multipliers mu > 0, and
    H = I + sum_i mu_i Hess c_i (the Lagrangian's Hessian), the solution map has

        dz / dz* = Q (Q^T H Q)^{-1} Q^T,   Q an orthonormal basis of null(C),

    so the vector-Jacobian product is  ct_xi* = N Q (Q^T H Q)^{-1} Q^T N^T ct_xi.

The curvature terms need each row's constraint function with the same scaling as its
multiplier: obstacles (1 - r) / ||grad r|| with r the normalised ellipse radius (the
polish's unit-normal rows), speed and acceleration ||v|| - v_max and ||a|| - a_max, lanes
linear. Multipliers are those of the polish's last convex subproblem at the solution. A
row is active when its multiplier exceeds its slack -c_i (the interior-point method's
indicator mu_i / (mu_i + s_i) > 1/2) and ``ACTIVE_MULTIPLIER`` (relative). The slack test
matters in float32: there the sub-QP leaves multipliers of about 1e-3 on inactive rows,
which a threshold on the multiplier alone counts as active (all rows, hence a zero
gradient). This assumes strict complementarity and linear independence of the active
gradients (rank is taken numerically, at ``rank_tolerance(dtype)``; degenerate rows then
drop out).

The scene (obstacles, ego state, lanes) is treated as a constant: its cotangent is zero.
Cost: one 1400 x 16 SVD and a 16 x 16 solve per sample, independent of the iterations,
so gradients through long runs neither explode nor cost memory.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from .projection import ProjectionSolver
from .projection.polish import polish
from .projection.problem import constraint_functions, null_space_frame
from .scene import Scene

#: a row is active when its multiplier exceeds this times max(1, max multiplier)
ACTIVE_MULTIPLIER = 1e-7
#: float64: singular values of the active Jacobian below this times the largest count as zero
RANK_TOLERANCE = 1e-9


def rank_tolerance(dtype) -> float:
    """Relative singular-value cut for the active Jacobian: ``RANK_TOLERANCE`` in float64,
    about 30 x machine epsilon above it in lower precision (float32: 3.6e-6)."""
    return max(RANK_TOLERANCE, 30.0 * float(jnp.finfo(dtype).eps))


def _solution(solver: ProjectionSolver, xi_star, scene: Scene, iterations: int | None):
    admm = solver.run(xi_star, scene, iterations=iterations).xi
    return polish(solver, xi_star, scene, admm, return_multipliers=True)


@functools.partial(jax.custom_vjp, nondiff_argnums=(0, 3))
def project_implicit(solver: ProjectionSolver, xi_star, scene: Scene, iterations: int | None = None):
    """Polished projection xi (2n,) of xi* (2n,); reverse mode by implicit differentiation."""
    return _solution(solver, xi_star, scene, iterations)[0].xi


def _forward(solver, xi_star, scene, iterations):
    result, multipliers = _solution(solver, xi_star, scene, iterations)
    return result.xi, (result.xi, xi_star, multipliers, scene)


def _backward(solver, iterations, res, ct_xi):
    xi, xi_star, mult, scene = res
    jac = solution_jacobian(solver, xi, xi_star, scene, mult)
    zero_scene = jax.tree_util.tree_map(jnp.zeros_like, scene)
    return jac.T @ ct_xi, zero_scene


project_implicit.defvjp(_forward, _backward)


def solution_jacobian(solver: ProjectionSolver, xi, xi_star, scene: Scene, multipliers):
    """d xi / d xi* (2n, 2n) at the KKT point xi with the polish's row multipliers (m,)."""
    dtype = xi.dtype
    basis = null_space_frame(solver, xi_star, scene)
    N, xp = basis  # (2n, r), (2n,)
    z = N.T @ (xi - xp)

    def constraint_values(zz):
        return constraint_functions(solver, xp + N @ zz, scene, at=xi)

    slack = jnp.maximum(-constraint_values(z), 0.0)
    large = multipliers > ACTIVE_MULTIPLIER * jnp.maximum(1.0, jnp.max(multipliers))
    lam = jnp.where(large & (multipliers > slack), multipliers, 0.0)
    H = jnp.eye(z.shape[0], dtype=dtype) + jax.hessian(lambda zz: jnp.dot(lam, constraint_values(zz)))(z)
    C = jax.jacfwd(constraint_values)(z) * (lam > 0)[:, None]  # active rows only
    _, s, Vt = jnp.linalg.svd(C, full_matrices=True)
    s_full = jnp.zeros(z.shape[0], dtype).at[: s.shape[0]].set(s[: z.shape[0]])
    free = (s_full <= rank_tolerance(dtype) * jnp.maximum(s_full[0], 1.0)).astype(dtype)  # null(C) directions
    V = Vt.T
    Hv = V.T @ H @ V
    Hf = free[:, None] * Hv * free[None, :] + jnp.diag(1.0 - free)
    Sv = free[:, None] * jnp.linalg.solve(Hf, jnp.diag(free))
    S = V @ Sv @ V.T
    return N @ S @ N.T
