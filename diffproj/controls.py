"""From a trajectory to (acceleration, steering) commands for a kinematic bicycle.

curvature kappa = (xd ydd - yd xdd) / (xd^2 + yd^2)^1.5, steering = atan(kappa L) clipped to
+-steer_max, acceleration = d|v|/dt = (xd xdd + yd ydd) / |v|. Divisions are guarded: below
``min_speed_for_curvature`` the curvature is 0 and the acceleration is the longitudinal one.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .basis import evaluate_axes, make_basis
from .config import BasisConfig, VehicleConfig


class Controls(NamedTuple):
    """Per time sample: acceleration (m/s^2), steering (rad), speed (m/s), heading (rad),
    curvature (1/m), and whether steering hit its limit."""

    acceleration: jax.Array
    steering: jax.Array
    speed: jax.Array
    heading: jax.Array
    curvature: jax.Array
    saturated: jax.Array


def trajectory_derivatives(xi, times, basis_config: BasisConfig = BasisConfig()):
    """x, y, xd, yd, xdd, ydd at ``times`` (s, NumPy, static) for xi (..., 2n)."""
    xi = jnp.asarray(xi)
    b0, b1, b2 = (jnp.asarray(m, xi.dtype) for m in make_basis(basis_config).evaluate(np.asarray(times)))
    return evaluate_axes(xi, b0) + evaluate_axes(xi, b1) + evaluate_axes(xi, b2)


def controls_from_trajectory(xi, times=None, basis_config: BasisConfig = BasisConfig(),
                             vehicle: VehicleConfig = VehicleConfig()) -> Controls:
    """Commands along xi (..., 2n) at ``times`` (default: the basis samples)."""
    if times is None:
        times = make_basis(basis_config).t
    _, _, xd, yd, xdd, ydd = trajectory_derivatives(xi, times, basis_config)
    sq = xd * xd + yd * yd
    moving = sq > vehicle.min_speed_for_curvature**2
    safe_sq = jnp.where(moving, sq, 1.0)
    speed = jnp.sqrt(safe_sq) * moving
    kappa = jnp.where(moving, (xd * ydd - yd * xdd) / (safe_sq * jnp.sqrt(safe_sq)), 0.0)
    accel = jnp.where(moving, (xd * xdd + yd * ydd) / jnp.sqrt(safe_sq), xdd)
    raw = jnp.arctan(kappa * vehicle.wheelbase)
    steering = jnp.clip(raw, -vehicle.steer_max, vehicle.steer_max)
    heading = jnp.where(moving, jnp.arctan2(yd, jnp.where(moving, xd, 1.0)), 0.0)
    return Controls(acceleration=accel, steering=steering, speed=speed, heading=heading,
                    curvature=kappa, saturated=jnp.abs(raw) > vehicle.steer_max)
