"""The polish: refine a projection answer to a KKT point of the projection problem.

Sequential convex programming: every constraint becomes a half-plane at the current point
and the QP that results is solved exactly in the null space of the boundary equalities by
the interior-point method of ``ipm``. ``polish`` refines one start or picks the best of
several (``best_start``); ``run_polished`` takes its starts from one ADMM run at the ramp
fractions ``POLISH_STARTS``. Meant for float64 verification and for users who need an
exact answer; the planners do not call it. The functions take the ``ProjectionSolver`` as
first argument.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..constraints import safe_inverse_norm
from ..scene import Scene
from ..tolerances import tolerances_for
from .ipm import solve_inequality_qp
from .problem import Residuals, _Problem, as_floating, blocks, build_problem, null_space_frame, violation
from .state import ProjectionState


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


def run_polished(solver, xi_star, scene: Scene, *, starts=POLISH_STARTS, iterations: int | None = None,
                 tol: float | None = None, **polish_kwargs) -> tuple[PolishResult, ProjectionState]:
    """``run`` (the fixed iterations, one penalty ramp), then ``polish`` from the ADMM
    iterates at the ramp fractions ``starts`` (default ``POLISH_STARTS``; 1.0 is the
    final iterate), keeping the best answer. Returns (the polished result, the ADMM
    run's final state). compare's default solver; float64 recommended."""
    xi_star = as_floating(xi_star)
    num_iter = solver.config.admm.iterations if iterations is None else int(iterations)
    state = solver.init(xi_star, scene, ramp=num_iter)
    done, points, out = 0, [], None
    for k in _start_iterations(num_iter, starts) or (0,):
        out = solver.run(xi_star, scene, iterations=k - done, state=state)
        state, done = out.state, k
        points.append(out.xi)
    if done < num_iter:
        out = solver.run(xi_star, scene, iterations=num_iter - done, state=state)
    return polish(solver, xi_star, scene, jnp.stack(points), tol=tol, **polish_kwargs), out

# ---------------------------------------------------------------- polish
def _half_planes(solver, z, prob: _Problem, frame):
    """Every constraint as a half-plane G z <= h at the reduced point z = [z_x, z_y].

    Obstacles: the tangent of the ellipse at the radial projection of the point onto its
    boundary (inside the feasible exterior, since the ellipse is convex); speed and
    acceleration bounds: the tangent of the circle at the radially scaled point (an outer
    approximation that re-linearisation tightens); lanes: exact. Unused obstacle slots
    get G = 0, h = 1. Rows are scaled to unit normals (metres, m/s, m/s^2)."""
    cfg = solver.config
    (Bx, By), (Dx, Dy), (Ex, Ey), (x0, y0, vx0, vy0, ax0, ay0) = frame
    rx = Bx.shape[1]
    zx, zy = z[:rx], z[rx:]
    x, y = x0 + Bx @ zx, y0 + By @ zy
    vx, vy = vx0 + Dx @ zx, vy0 + Dy @ zy
    ax, ay = ax0 + Ex @ zx, ay0 + Ey @ zy
    a, b = cfg.problem.ellipse_a, cfg.problem.ellipse_b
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

    blocks = [(G_obs, h_obs), circle(vx, vy, Dx, Dy, vx0, vy0, cfg.problem.v_max),
              circle(ax, ay, Ex, Ey, ax0, ay0, cfg.problem.a_max)]
    if cfg.problem.v_min > 0:
        blocks.append(circle(vx, vy, Dx, Dy, vx0, vy0, cfg.problem.v_min, outer=False))
    zeros = jnp.zeros_like(Bx)
    blocks.append((jnp.concatenate([zeros, By], axis=1), prob.lanes[1] - y0))
    blocks.append((jnp.concatenate([zeros, -By], axis=1), y0 - prob.lanes[0]))
    return jnp.concatenate([g for g, _ in blocks]), jnp.concatenate([h for _, h in blocks])

def polish(solver, xi_star, scene: Scene, xi, *, steps: int = 16, qp_iterations: int = 40,
           elastic_penalty: float = 1e6, tol: float | None = None, return_multipliers: bool = False):
    """Refine a projection answer xi (2n,) to a KKT point of the projection problem;
    xi (m, 2n) polishes each of m starts and returns the best answer (``best_start``):
    ``start`` in the result says which row it came from.

    One start, ``_polish_start``:

    Sequential convex programming: each of ``steps`` steps replaces every constraint by
    a half-plane at the current point (``_half_planes``) and solves the resulting QP in
    the null space of the boundary equalities exactly, by an interior-point method
    (``ipm.solve_inequality_qp``, ``qp_iterations`` Newton steps). Obstacle half-planes lie in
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
        out, mult = _polish_start(solver, xi_star, scene, xi, **kwargs)
    elif xi.ndim == 2:
        outs, mults = jax.vmap(lambda c: _polish_start(solver, xi_star, scene, c, **kwargs))(xi)
        pick = best_start(outs, _polish_tol(solver, xi_star, tol))
        out = jax.tree_util.tree_map(lambda a: a[pick], outs)._replace(start=pick)
        mult = mults[pick]
    else:
        raise ValueError(f"polish: xi must have shape (2n,) or (m, 2n), got {xi.shape}")
    return (out, mult) if return_multipliers else out

def _polish_tol(solver, xi_star, tol):
    """``tol``, default ``tolerances.projection_residual`` of xi*'s dtype."""
    return tolerances_for(as_floating(xi_star).dtype).projection_residual if tol is None else float(tol)

def _reduced(solver, xi_star, scene: Scene):
    """The polish's coordinates: (problem, frame of ``_half_planes``, z* (r,), (N_x, N_y, xp_x,
    xp_y)) with xi = xp + N z per axis, N orthonormal bases of null(A)."""
    xi_star = as_floating(xi_star)
    n = solver.num_coefficients
    mats = solver.matrices
    prob = build_problem(solver, xi_star, scene)
    cast = functools.partial(jnp.asarray, dtype=xi_star.dtype)
    N, xp = null_space_frame(solver, xi_star, scene)
    rx = mats.NV_x.shape[2]
    N_x, N_y = N[:n, :rx], N[n:, rx:]  # orthonormal bases of null(A) per axis
    xp_x, xp_y = xp[:n], xp[n:]
    F = cast(mats.F)
    num = F.shape[0] // 3
    W, Wd, Wdd = F[:num], F[num:2 * num], F[2 * num:]
    frame = ((W @ N_x, W @ N_y), (Wd @ N_x, Wd @ N_y), (Wdd @ N_x, Wdd @ N_y),
             (W @ xp_x, W @ xp_y, Wd @ xp_x, Wd @ xp_y, Wdd @ xp_x, Wdd @ xp_y))
    z_star = jnp.concatenate([N_x.T @ prob.anchor[0], N_y.T @ prob.anchor[1]])
    return prob, frame, z_star, (N_x, N_y, xp_x, xp_y)


def _coordinates(c, N_x, N_y, xp_x, xp_y):
    """Reduced coordinates z (r,) of coefficients c (2, n): xi = xp + N z per axis."""
    return jnp.concatenate([N_x.T @ (c[0] - xp_x), N_y.T @ (c[1] - xp_y)])


def first_subproblem(solver, xi_star, scene: Scene, xi):
    """The convex subproblem of the polish's first step at xi (2n,): (H, g, G, h, z) with
    min 1/2 z'^T H z' + g^T z' s.t. G z' <= h in the null-space coordinates, z the point xi
    (``ipm.solve_inequality_qp`` solves it from z). No curvature yet: H = I."""
    prob, frame, z_star, (N_x, N_y, xp_x, xp_y) = _reduced(solver, xi_star, scene)
    z = _coordinates(jnp.asarray(xi, z_star.dtype).reshape(2, -1), N_x, N_y, xp_x, xp_y)
    G, h = _half_planes(solver, z, prob, frame)
    H = jnp.eye(z.shape[0], dtype=z.dtype)
    return H, z - z_star - H @ z, G, h, z


def _polish_start(solver, xi_star, scene: Scene, xi, *, steps, qp_iterations, elastic_penalty, tol):
    """``polish`` from one start xi (2n,): (PolishResult, multipliers)."""

    xi_star = as_floating(xi_star)
    dtype = xi_star.dtype
    tol = _polish_tol(solver, xi_star, tol)
    n = solver.num_coefficients
    prob, frame, z_star, (N_x, N_y, xp_x, xp_y) = _reduced(solver, xi_star, scene)
    rx = N_x.shape[1]

    def lift(z):
        return jnp.concatenate([xp_x + N_x @ z[:rx], xp_y + N_y @ z[rx:]])

    def score(c):
        _, _, pos, vel, acc = blocks(solver, c.reshape(2, n))
        res = violation(solver, pos, vel, acc, prob)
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
    z0 = _coordinates(c, N_x, N_y, xp_x, xp_y)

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
        G, h = _half_planes(solver, z, prob, frame)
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

    m_rows = (K + 2 + (1 if solver.config.problem.v_min > 0 else 0) + 2) * num_s
    best0 = (xi, res0, obj0, jnp.asarray(False), jnp.zeros((), jnp.int32), jnp.zeros((), dtype),
             jnp.zeros(m_rows, dtype))
    (_, _, best), _ = jax.lax.scan(body, (z0, jnp.zeros(m_rows, dtype), best0),
                                   jnp.arange(steps, dtype=jnp.int32))
    c, res, obj, polished, k, gap, mult = best
    out = PolishResult(xi=c, residual=res, objective=obj, polished=polished, steps=k, qp_gap=gap,
                       start=jnp.zeros((), jnp.int32))
    return out, mult

