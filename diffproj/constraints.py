"""Closed-form constraint steps of the projection, trig-free and finite everywhere.

Each function returns the *residual* ``f - e`` between the trajectory samples ``f`` and
their projection ``e`` onto the constraint set, which is what the projection's
multiplier and coefficient updates need (paper appendix, eq. for f_o, f_v, f_a).

The paper's angle steps ``alpha = atan2(.)`` followed by ``d = ...`` reduce to algebra:
with ``(u, v) = (w_c / a, w_s / b)`` and ``r = ||(u, v)||``, the optimal ``alpha`` has
``cos = u / r, sin = v / r`` and then ``d = max(1, r)`` exactly, so the residual is a radial
scaling. Divisions use a safe reciprocal norm: at a zero vector (ego on top of an obstacle,
zero velocity, zero acceleration at t = 0) the direction defaults to +x, so values and
gradients stay finite.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import lax

# Squared norms below this are treated as zero (direction undefined -> +x).
# 1e-12 keeps every reciprocal and its derivative well inside float32 range.
TINY_SQUARED_NORM = 1e-12


def safe_inverse_norm(u, v):
    """(ok, 1/||(u, v)||) where ok marks vectors long enough to have a direction."""
    sq = u * u + v * v
    ok = sq > TINY_SQUARED_NORM
    return ok, lax.rsqrt(jnp.where(ok, sq, 1.0))


def safe_norm(sum_of_squares):
    """sqrt with a zero (sub)gradient at 0 instead of inf*0 = NaN."""
    pos = sum_of_squares > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sum_of_squares, 1.0)), 0.0)


def normalised_obstacle_residual(u, v):
    """Residual of a point (u, v) against the unit disc's exterior (any common shape).

    In the ellipse's normalised coordinates (offset from the centre divided by the semi-axes)
    the exterior projection is radial: the residual is -(u, v) max(1/r - 1, 0), r = ||(u, v)||.
    Within r <= 1e-6 the direction defaults to +x: (u - 1, v). The projection's loop calls
    this on its B x K x N obstacle pass, so it keeps to one select on the push factor."""
    sq = u * u + v * v
    ok = sq > TINY_SQUARED_NORM
    push = jnp.where(ok, jnp.maximum(lax.rsqrt(jnp.maximum(sq, TINY_SQUARED_NORM)) - 1.0, 0.0), -1.0)
    return -u * push - (~ok).astype(push.dtype), -v * push


def obstacle_residual(x, y, obs_x, obs_y, a, b):
    """Residual of x, y (num,) against ellipses (semi-axes a, b) centred at obs (K, num).

    Outside an ellipse the residual is zero; inside, it is the offset to the boundary point
    on the ray through the ellipse centre in normalised coordinates. Shapes (K, num).
    """
    qu, qv = normalised_obstacle_residual((x - obs_x) / a, (y - obs_y) / b)
    return a * qu, b * qv


# Deep inside a lower bound's disc (||(x, y)|| < DIRECTION_FREEZE * lo) the radial step's
# direction is held constant for differentiation (its value is unchanged). The direction's
# derivative is ~ lo / ||(x, y)||: a standing start with v_min > 0 put speeds of ~1e-30 m/s
# there, and 100 unrolled float32 iterations multiplied those factors past float32's range
# (gradient 7e30 at a lateral acceleration of 1e-25 m/s^2, NaN at 1e-30). Holding the
# direction below 0.1 lo still left gradients of 1e17-1e19 there; below 0.5 lo, 7-13.
DIRECTION_FREEZE = 0.5


def norm_bound_residual(x, y, lo, hi, lower_active):
    """Residual of lo <= ||(x, y)|| <= hi (radial clip); bounds may be per-sample arrays.

    ``lower_active`` (1 or 0, may be an array) says what a (near-)zero vector does: project
    onto the lower bound along +x (1, for lo > 0), or count as feasible (0). Below
    ``DIRECTION_FREEZE * lo`` the direction of the step onto the lower bound is a constant
    for ``jax.grad`` and ``jax.jvp`` (the same value, a bounded derivative)."""
    ok, inv_s = safe_inverse_norm(x, y)
    shrink = 1.0 - jnp.clip(1.0, lo * inv_s, hi * inv_s)  # 1 - clip(s, lo, hi) / s
    deep = ok & (DIRECTION_FREEZE * lo * inv_s > 1.0)
    ux, uy = lax.stop_gradient(x * inv_s), lax.stop_gradient(y * inv_s)
    rx = jnp.where(ok, jnp.where(deep, x - lo * ux, x * shrink), lower_active * (x - lo))
    ry = jnp.where(ok, jnp.where(deep, y - lo * uy, y * shrink), lower_active * y)
    return rx, ry


def velocity_residual(xd, yd, v_min, v_max):
    """Residual of the speed bound v_min <= ||(xd, yd)|| <= v_max, shapes (num,)."""
    return norm_bound_residual(xd, yd, v_min, v_max, 1.0 if v_min > 0 else 0.0)


def acceleration_residual(xdd, ydd, a_max):
    """Residual of ||(xdd, ydd)|| <= a_max, shapes (num,)."""
    return norm_bound_residual(xdd, ydd, 0.0, a_max, 0.0)


def lane_residual(y, lower, upper):
    """(above, below) >= 0: how far y (num,) exceeds upper and falls short of lower.

    Equals the slack form G xi - y_lane + s with s = max(0, y_lane - G xi), G = [W; -W].
    """
    return jnp.maximum(y - upper, 0.0), jnp.maximum(lower - y, 0.0)
