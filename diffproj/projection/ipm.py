"""A small dense interior-point method for the polish step of the projection.

Solves, for one problem (``jax.vmap`` it for many),

    minimize 1/2 z^T H z + g^T z + M sum(t)   subject to   G z <= h + t,  t >= 0

(z (r,), G (m, r), h (m,); t elastic relaxations at an exact-penalty price M) by Mehrotra's
predictor-corrector primal-dual method. The relaxations are eliminated row by row, so each
Newton step is one r x r solve with H + G^T D G, D diagonal. r is small (the free coefficients after the boundary equalities,
about 16), m is large (one row per obstacle and time sample), so forming M costs
O(m r^2) and the solve O(r^3). The Cholesky factorisation is written out as a short loop
over columns in plain jnp, so the iteration contains no LAPACK call (those misbehaved
inside vmapped loops on the 2-core CPU machine) and runs in any dtype.

Used by the polish (``polish.polish``, diffproj/projection/polish.py), which replaces each
constraint by a half-plane at the current point and calls this repeatedly (sequential convex
programming).
Rows that should not bind are passed with G = 0 and h = 1.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


class QPSolution(NamedTuple):
    """z (r,) the minimiser; multiplier (m,) lambda >= 0 of G z <= h + t; elastic (m,)
    t >= 0, the relaxation used (0 where the row holds); gap () the mean complementarity;
    dual () max-norm of H z + g + G^T lambda (stationarity)."""

    z: jax.Array
    multiplier: jax.Array
    elastic: jax.Array
    gap: jax.Array
    dual: jax.Array


def cholesky_solve(M, rhs):
    """Solve M x = rhs for a symmetric positive definite M (r, r), rhs (r,).

    Column-by-column Cholesky (r is static and small) and two triangular sweeps, all in
    plain jnp so that it runs inside vmapped while/scan loops in any dtype."""
    r = M.shape[0]
    L = jnp.zeros_like(M)
    for j in range(r):
        d = M[j, j] - jnp.sum(L[j, :j] * L[j, :j])
        ljj = jnp.sqrt(jnp.maximum(d, jnp.finfo(M.dtype).tiny))
        col = (M[j + 1:, j] - L[j + 1:, :j] @ L[j, :j]) / ljj
        L = L.at[j, j].set(ljj).at[j + 1:, j].set(col)
    ys = []
    for i in range(r):  # forward: L y = rhs
        acc = rhs[i] - sum(L[i, k] * ys[k] for k in range(i)) if i else rhs[i]
        ys.append(acc / L[i, i])
    xs = [None] * r
    for i in reversed(range(r)):  # backward: L^T x = y
        acc = ys[i] - sum(L[k, i] * xs[k] for k in range(i + 1, r)) if i < r - 1 else ys[i]
        xs[i] = acc / L[i, i]
    return jnp.stack(xs)


def _max_step(v, dv):
    """Largest alpha in (0, 1] with v + alpha dv >= 0 (v > 0), times 0.99 when it binds."""
    ratio = jnp.where(dv < 0, -v / jnp.where(dv < 0, dv, -1.0), jnp.inf)
    alpha = jnp.min(ratio)
    return jnp.where(alpha >= 1.0, 1.0, 0.99 * alpha)


def solve_inequality_qp(H, g, G, h, z0, *, penalty: float = 1e4, iterations: int = 30) -> QPSolution:
    """min 1/2 z^T H z + g^T z + penalty sum(t)  s.t.  G z <= h + t,  t >= 0.

    The elastic variables t make every subproblem feasible (with ``penalty`` above the
    largest multiplier they are 0 whenever G z <= h can hold, and then z solves the plain
    QP); from an infeasible point they let the sequential method move towards feasibility
    instead of failing. H (r, r) positive definite. ``iterations`` Mehrotra steps (a fixed
    count: jit- and vmap-friendly; the state freezes once converged). Starts at z0 with
    lambda = 1, mu_t = penalty - 1, t = max(G z0 - h, 0) + 1 / mu_t, s = max(h - G z0 + t, 1)."""
    dtype = g.dtype
    m = G.shape[0]
    M = jnp.asarray(penalty, dtype)
    eps = jnp.finfo(dtype).eps
    tiny = jnp.finfo(dtype).tiny
    z = z0
    lam = jnp.ones(m, dtype)  # of G z - t + s = h
    mu_t = M - lam  # of t >= 0 (stationarity in t: M = lam + mu_t)
    # t = the row's violation + 1 / mu_t, so that t mu_t = 1 on the rows that hold (t = violation
    # + 1 put t mu_t near the price on every row: at 1e9, in the multistart polish, 40 steps
    # then ended with gaps up to 1.7e3 from feasible starts); s = max(h - G z + t, 1), the
    # primal residual G z - t + s - h (at most 1, on the rows within 1 of their bound) left to
    # the Newton steps. t = 1 / mu_t on every row failed from infeasible starts instead (up to
    # 30 % above the optimum after 40 steps): docs/convergence.md, "The polish's subproblems"
    t = jnp.maximum(G @ z - h, 0.0) + 1.0 / mu_t
    s = jnp.maximum(h - G @ z + t, 1.0)
    scale = 1.0 + jnp.max(jnp.abs(g)) + jnp.max(jnp.abs(h))

    def residuals(z, s, lam, t, mu_t):
        return (H @ z + g + G.T @ lam, M - lam - mu_t, G @ z - t + s - h)

    def newton(state, r_c1, r_c2):
        z, s, lam, t, mu_t = state
        r_z, r_t, r_1 = residuals(*state)
        d = 1.0 / (t / mu_t + s / lam)
        rho = r_1 + (r_c2 + t * r_t) / mu_t - r_c1 / lam
        dz = cholesky_solve(H + (G.T * d) @ G, -r_z - G.T @ (d * rho))
        dlam = d * (G @ dz + rho)
        dmu = r_t - dlam
        ds = -(r_c1 + s * dlam) / lam
        dt = -(r_c2 + t * dmu) / mu_t
        return dz, ds, dlam, dt, dmu

    def length(state, step):
        _, s, lam, t, mu_t = state
        _, ds, dlam, dt, dmu = step
        return jnp.minimum(jnp.minimum(_max_step(s, ds), _max_step(lam, dlam)),
                           jnp.minimum(_max_step(t, dt), _max_step(mu_t, dmu)))

    def body(state, _):
        z, s, lam, t, mu_t = state
        mu = (jnp.dot(s, lam) + jnp.dot(t, mu_t)) / (2 * m)
        r_z, r_t, r_1 = residuals(*state)
        # converged: stop, since past this point lambda / s spans ~1/eps^2 and the Newton
        # systems lose all accuracy
        done = (mu <= 100.0 * eps * scale) & (jnp.max(jnp.abs(r_z)) <= 1e3 * eps * scale) \
            & (jnp.max(jnp.abs(r_1)) <= 1e3 * eps * scale)
        aff = newton(state, s * lam, t * mu_t)  # predictor (affine scaling)
        a = length(state, aff)
        _, ds_a, dl_a, dt_a, dm_a = aff
        mu_aff = (jnp.dot(s + a * ds_a, lam + a * dl_a) + jnp.dot(t + a * dt_a, mu_t + a * dm_a)) / (2 * m)
        sigma = jnp.clip((mu_aff / jnp.maximum(mu, tiny)) ** 3, 0.0, 1.0)
        step = newton(state, s * lam + ds_a * dl_a - sigma * mu, t * mu_t + dt_a * dm_a - sigma * mu)
        # one step length for primal and dual: with a Hessian, separate lengths would
        # leave the (linear) stationarity residual unreduced
        a = length(state, step)
        new = tuple(v + a * dv for v, dv in zip(state, step))
        new = (new[0],) + tuple(jnp.maximum(v, tiny) for v in new[1:])
        ok = ~done & jnp.all(jnp.stack([jnp.all(jnp.isfinite(v)) for v in new]))
        return jax.tree_util.tree_map(lambda n, o: jnp.where(ok, n, o), new, state), None

    state, _ = jax.lax.scan(body, (z, s, lam, t, mu_t), None, length=iterations)
    z, s, lam, t, mu_t = state
    return QPSolution(z=z, multiplier=lam, elastic=t, gap=(jnp.dot(s, lam) + jnp.dot(t, mu_t)) / (2 * m),
                      dual=jnp.max(jnp.abs(H @ z + g + G.T @ lam)))
