"""One ADMM iteration on the packed loop carry, and the loop around it.

On a CPU the iteration is bound by its passes over the B x K x N obstacle duals and by the
number of separate loops XLA makes of it, so the loop carries the duals packed (``_Carry``;
``Duals`` stays the public form):
- the obstacle duals as one complex array u + i v, scaled to the ellipse's normalised
  coordinates (y_x = rho_x(s) a u, y_y = rho_y(s) b v, at the s that made them; a change
  of s multiplies z's dual term by s_old / s_new). The obstacle step is then
  u_new = -z max(1/|z| - 1, 0) on z = pos / (a, b) + u s_old / s_new - centre / (a, b):
  one fused loop that reads and writes each dual once, with no mask (empty slots sit at a
  far centre, where the step is exactly 0);
- the speed, acceleration and lane duals as two real arrays (x, y) in the row order of
  F xi, one pass for all three (each row a norm bound lo <= |.| <= hi and a lane clip);
- F^T y, so that the gradient's F^T (2 y_{k+1} - y_k) never re-reads the previous duals
  (XLA can then update them in place instead of copying them every iteration);
- and the xi-step of both axes as three products with block matrices.
Measured on a 2-core Intel AVX-512 machine (float32, batch 1000 x 100 iterations, planner
mode): about 345 ms with the duals unpacked, 176-190 ms packed (benchmarks/README.md);
``project_batch`` splitting the batch across one host CPU device per core: 128-134 ms.

The functions take the ``ProjectionSolver`` (its ``config`` and ``matrices``) as first
argument.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..constraints import norm_bound_residual, normalised_obstacle_residual
from .problem import _Problem, blocks, obstacle_metric, violation
from .state import Duals, _Carry


def iterate(solver, prob: _Problem, c, y: _Carry, s):
    """One ADMM iteration at penalty factor s: returns (xi_{k+1}, y_{k+1}, violation of xi_k).

    Laid out for few, large fused loops (benchmarks/README.md): one B x K x N
    pass over the scaled complex obstacle duals, one pass over the other rows in the
    layout of F xi, one product with F for the duals' pull, and the xi-step of both axes
    as three block products."""
    cfg = solver.config
    F, num, pos, vel, acc = blocks(solver, c)
    norms = violation(solver, pos, vel, acc, prob, slots_first=True)
    a, b = cfg.problem.ellipse_a, cfg.problem.ellipse_b
    wx, wy = obstacle_metric(cfg)
    r_ox, r_oy = s * cfg.admm.rho_obstacle * wx, s * cfg.admm.rho_obstacle * wy
    # obstacles, in normalised coordinates: z = F xi + y / rho is (pos / (a, b) + ratio U)
    # with U the carried scaled duals; the exterior projection of z is radial there, so
    # the new scaled dual is z - Pi(z) = -z max(1/|z| - 1, 0) (exact: constraints.py's
    # obstacle_residual divided by (a, b)); at |z| <= 1e-6 the push is along +x
    ratio = y.scale / s
    un = (pos[0] * (1.0 / a))[None] + ratio * jnp.real(y.obstacle) - prob.far_x
    vn = (pos[1] * (1.0 / b))[None] + ratio * jnp.imag(y.obstacle) - prob.far_y
    obstacle = jax.lax.complex(*normalised_obstacle_residual(un, vn))
    # the speed, acceleration and lane rows in one pass, x and y per row of F xi:
    # per row a norm bound lo <= ||(x, y)|| <= hi and a lane clip of y (each inactive
    # where it does not apply)
    r_v, r_a, r_l = s * cfg.admm.rho_velocity, s * cfg.admm.rho_acceleration, s * cfg.admm.rho_lane
    big = 1e30
    dtype = c.dtype
    block = lambda p, v, q: jnp.concatenate([jnp.full(num, p, dtype), jnp.full(num, v, dtype),  # noqa: E731
                                             jnp.full(num, q, dtype)])
    rho_row = block(r_l, r_v, r_a)
    inv_row = block(1.0 / r_l, 1.0 / r_v, 1.0 / r_a)
    lane_lo = jnp.pad(jnp.full(num, prob.lanes[0], dtype), (0, 2 * num), constant_values=-big)
    lane_hi = jnp.pad(jnp.full(num, prob.lanes[1], dtype), (0, 2 * num), constant_values=big)
    Z = jnp.concatenate([pos, vel, acc], axis=1)  # (2, 3 num)
    zx = Z[0] + y.rows[0] * inv_row
    zy = Z[1] + y.rows[1] * inv_row
    qx, qy = norm_bound_residual(zx, zy, block(0.0, cfg.problem.v_min, 0.0),
                                 block(big, cfg.problem.v_max, cfg.problem.a_max),
                                 block(0.0, 1.0 if cfg.problem.v_min > 0 else 0.0, 0.0))
    rows = (rho_row * qx, rho_row * (qy + (zy - jnp.clip(zy, lane_lo, lane_hi))))
    total = jnp.sum(obstacle, axis=0)
    # F^T y_{k+1}, (2, n): the rows' pull plus the obstacles' (their rows are W's)
    W = F[:num]
    pull = jnp.stack([rows[0] @ F + (r_ox * a * jnp.real(total)) @ W,
                      rows[1] @ F + (r_oy * b * jnp.imag(total)) @ W])
    # gradient of the xi-step's objective at xi_k: w (xi - xi*) + F^T (2 y_{k+1} - y_k);
    # then the null-space step with the equality defect r = b - A xi_k (diffproj/projection/admm.py)
    w = cfg.admm.rho_anchor
    g = (w * (c - prob.anchor) + 2.0 * pull - y.pull).reshape(-1)
    cf = c.reshape(-1)
    rb = prob.rhs - cf @ prob.equality
    t = jnp.concatenate([g, s * rb]) @ prob.reduce
    d = t / (w + s * prob.eig)
    c1 = cf + jnp.concatenate([-d, rb]) @ prob.expand
    return c1.reshape(c.shape), _Carry(obstacle, rows, pull, jnp.asarray(s, dtype) + 0 * y.scale), norms


def pack(solver, y: Duals, prob: _Problem, s) -> _Carry:
    """Duals -> the loop's carry (``_Carry``) at penalty factor s; empty slots are masked."""
    cfg = solver.config
    wx, wy = obstacle_metric(cfg)
    rows = (jnp.concatenate([jnp.zeros_like(y.lane), y.velocity_x, y.acceleration_x]),
            jnp.concatenate([y.lane, y.velocity_y, y.acceleration_y]))
    lam = coefficient_multiplier(solver, y, prob, y.lane.dtype)
    ux = y.obstacle_x * prob.mask / (s * cfg.admm.rho_obstacle * wx * cfg.problem.ellipse_a)
    uy = y.obstacle_y * prob.mask / (s * cfg.admm.rho_obstacle * wy * cfg.problem.ellipse_b)
    return _Carry(jax.lax.complex(ux, uy), rows, -lam, jnp.asarray(s, y.lane.dtype))


def unpack(solver, y: _Carry) -> Duals:
    """The loop's carry -> Duals (unscaled, at the carry's penalty factor)."""
    cfg = solver.config
    wx, wy = obstacle_metric(cfg)
    rx, ry = y.rows
    num = rx.shape[-1] // 3
    sx = y.scale * cfg.admm.rho_obstacle * wx * cfg.problem.ellipse_a
    sy = y.scale * cfg.admm.rho_obstacle * wy * cfg.problem.ellipse_b
    return Duals(sx * jnp.real(y.obstacle), sy * jnp.imag(y.obstacle), rx[num:2 * num], ry[num:2 * num],
                 rx[2 * num:], ry[2 * num:], ry[:num])


def coefficient_multiplier(solver, y: Duals, prob: _Problem, dtype) -> jax.Array:
    """lam = -F^T y (2, n): the duals' net pull in coefficient space."""
    F = jnp.asarray(solver.matrices.F, dtype)
    num = F.shape[0] // 3
    W, Wd, Wdd = F[:num], F[num:2 * num], F[2 * num:]
    px = jnp.sum(y.obstacle_x * prob.mask, axis=0)
    py = jnp.sum(y.obstacle_y * prob.mask, axis=0) + y.lane
    lx = px @ W + y.velocity_x @ Wd + y.acceleration_x @ Wdd
    ly = py @ W + y.velocity_y @ Wd + y.acceleration_y @ Wdd
    return -jnp.stack([lx, ly])


def lift(solver, lam, prob: _Problem, dtype) -> Duals:
    """Duals y = -R F pinv(G) lam (R the rows' penalties), so that -F^T y = lam."""
    cfg = solver.config
    F = jnp.asarray(solver.matrices.F, dtype)
    num = F.shape[0] // 3
    d = jnp.stack([prob.lift_x @ lam[0], prob.lift_y @ lam[1]])  # (2, n)
    pos, vel, acc = -d @ F[:num].T, -d @ F[num:2 * num].T, -d @ F[2 * num:].T
    K = cfg.problem.max_obstacles
    wx, wy = obstacle_metric(cfg)
    ox = jnp.broadcast_to(cfg.admm.rho_obstacle * wx * pos[0][None], (K, num)) * prob.mask
    oy = jnp.broadcast_to(cfg.admm.rho_obstacle * wy * pos[1][None], (K, num)) * prob.mask
    return Duals(ox, oy, cfg.admm.rho_velocity * vel[0], cfg.admm.rho_velocity * vel[1],
                 cfg.admm.rho_acceleration * acc[0], cfg.admm.rho_acceleration * acc[1], cfg.admm.rho_lane * pos[1])


def _scan(step, carry, length: int, checkpoint: bool):
    """lax.scan of ``step``; with checkpoint, segments of ~sqrt(N) iterations (and each
    iteration within them) are rematerialised in reverse mode, so memory holds about
    2 sqrt(N) carries and one iteration's intermediates instead of N of each."""
    if not checkpoint:
        return jax.lax.scan(step, carry, None, length=length)
    step = jax.checkpoint(step)
    if length < 4:
        return jax.lax.scan(step, carry, None, length=length)
    seg = max(1, int(round(length ** 0.5)))
    outer, rest = divmod(length, seg)

    @jax.checkpoint
    def segment(c, _):
        return jax.lax.scan(step, c, None, length=seg)

    carry, hist = jax.lax.scan(segment, carry, None, length=outer)
    hist = jax.tree_util.tree_map(lambda h: h.reshape((outer * seg,) + h.shape[2:]), hist)
    if rest:
        carry, tail = jax.lax.scan(step, carry, None, length=rest)
        hist = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), hist, tail)
    return carry, hist
