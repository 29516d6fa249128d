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


def obstacle_residual(x, y, obs_x, obs_y, a, b):
    """Residual of x, y (num,) against ellipses (semi-axes a, b) centred at obs (K, num).

    Outside an ellipse the residual is zero; inside, it is the offset to the boundary point
    on the ray through the ellipse centre in normalised coordinates. Shapes (K, num).
    """
    wc = x - obs_x
    ws = y - obs_y
    ok, inv_r = safe_inverse_norm(wc / a, ws / b)
    push = jnp.maximum(inv_r - 1.0, 0.0)  # max(1, r) / r - 1
    rx = jnp.where(ok, -wc * push, wc - a)
    ry = jnp.where(ok, -ws * push, ws)
    return rx, ry


def velocity_residual(xd, yd, v_min, v_max):
    """Residual of the speed bound v_min <= ||(xd, yd)|| <= v_max, shapes (num,)."""
    ok, inv_s = safe_inverse_norm(xd, yd)
    shrink = 1.0 - jnp.clip(1.0, v_min * inv_s, v_max * inv_s)  # 1 - clip(s, lo, hi) / s
    if v_min > 0:  # no direction: project onto the lower bound along +x
        rx = jnp.where(ok, xd * shrink, xd - v_min)
        ry = jnp.where(ok, yd * shrink, yd)
    else:  # a (near-)zero velocity satisfies 0 <= |v| <= v_max
        rx = jnp.where(ok, xd * shrink, 0.0)
        ry = jnp.where(ok, yd * shrink, 0.0)
    return rx, ry


def acceleration_residual(xdd, ydd, a_max):
    """Residual of ||(xdd, ydd)|| <= a_max, shapes (num,)."""
    ok, inv_s = safe_inverse_norm(xdd, ydd)
    shrink = jnp.maximum(1.0 - a_max * inv_s, 0.0)
    rx = jnp.where(ok, xdd * shrink, 0.0)
    ry = jnp.where(ok, ydd * shrink, 0.0)
    return rx, ry


def lane_residual(y, lower, upper):
    """(above, below) >= 0: how far y (num,) exceeds upper and falls short of lower.

    Equals the slack form G xi - y_lane + s with s = max(0, y_lane - G xi), G = [W; -W].
    """
    return jnp.maximum(y - upper, 0.0), jnp.maximum(lower - y, 0.0)
