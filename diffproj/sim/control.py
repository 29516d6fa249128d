"""Plan -> highway-env continuous action, inverting highway-env's kinematic bicycle.

highway-env moves a vehicle of length L along heading + beta, beta = atan(tan(delta) / 2),
and turns its heading at v sin(beta) / (L / 2). An action is held for one policy interval
dt, so the command for [t0, t0 + dt] is chosen to land on the plan at t0 + dt:

- acceleration = (|v_plan(t0 + dt)| - v_now) / dt, so the speed matches at the interval end;
- beta solves beta + c sin(beta) = psi_plan(t0 + dt) - heading_now with c = v_mean dt / (L / 2),
  so the direction of travel matches at the interval end (the slip angle changes the direction
  at once, the heading then turns during the interval); steering = atan(2 tan(beta)).

Both are clipped explicitly to [-a_max, a_max] and [-steer_max, steer_max], and the clip is
reported; the action ranges given to highway-env are the same limits, so its own clipping
never changes a command.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..basis import evaluate_axes, make_basis
from ..config import BasisConfig


class Command(NamedTuple):
    acceleration: float  # m/s^2, after clipping
    steering: float  # rad, after clipping
    clipped: bool  # either command hit its limit
    action: np.ndarray  # (2,) normalised for highway-env's ContinuousAction


def plan_state(xi, t: float, basis_config: BasisConfig = BasisConfig()):
    """(position (2,), velocity (2,), acceleration (2,)) of the plan at time t (s)."""
    xi = np.asarray(xi, dtype=np.float64)
    rows = (m[0] for m in make_basis(basis_config).evaluate(np.array([t])))
    return tuple(np.array(evaluate_axes(xi, row)) for row in rows)


def _solve_beta(target: float, c: float) -> float:
    """beta with beta + c sin(beta) = target (monotone for c >= 0), by Newton's method."""
    beta = target / (1.0 + c)
    for _ in range(20):
        g = beta + c * np.sin(beta) - target
        step = g / (1.0 + c * np.cos(beta))
        beta -= step
        if abs(step) < 1e-12:
            break
    return float(beta)


def command_for_interval(xi, t0: float, dt: float, *, speed: float, heading: float, length: float,
                         a_max: float, steer_max: float,
                         basis_config: BasisConfig = BasisConfig()) -> Command:
    """Action to hold over [t0, t0 + dt] from the current speed (m/s) and body heading (rad)."""
    _, vel1, _ = plan_state(xi, t0 + dt, basis_config)
    speed1 = float(np.hypot(*vel1))
    accel_raw = (speed1 - speed) / dt
    accel = float(np.clip(accel_raw, -a_max, a_max))
    if speed1 > 1e-6:
        psi1 = float(np.arctan2(vel1[1], vel1[0]))
    else:  # the plan stops: keep the current direction
        psi1 = heading
    v_mean = max(0.5 * (speed + speed + accel * dt), 0.0)
    c = v_mean * dt / (0.5 * length)
    target = float(np.angle(np.exp(1j * (psi1 - heading))))
    beta = _solve_beta(target, c)
    beta = float(np.clip(beta, -np.pi / 2 + 1e-6, np.pi / 2 - 1e-6))
    steer_raw = float(np.arctan(2.0 * np.tan(beta)))
    steering = float(np.clip(steer_raw, -steer_max, steer_max))
    clipped = bool(abs(accel_raw) > a_max or abs(steer_raw) > steer_max)
    action = np.array([accel / a_max, steering / steer_max], dtype=np.float64)
    return Command(acceleration=accel, steering=steering, clipped=clipped, action=action)


def road_acceleration(command: Command, speed: float, direction: float, length: float) -> np.ndarray:
    """(2,) road-frame acceleration in m/s^2 the ego is under while holding ``command``:
    along-track ``acceleration`` plus centripetal v^2 kappa, kappa = 2 sin(beta) / L."""
    beta = np.arctan(0.5 * np.tan(command.steering))
    kappa = 2.0 * np.sin(beta) / length
    along, across = command.acceleration, speed * speed * kappa
    c, s = np.cos(direction), np.sin(direction)
    return np.array([along * c - across * s, along * s + across * c])


def open_loop_commands(xi, steps: int, dt: float, *, speed: float, heading: float, length: float,
                       a_max: float, steer_max: float,
                       basis_config: BasisConfig = BasisConfig()) -> list[Command]:
    """Commands for ``steps`` intervals of ``dt`` computed from the plan alone: the speed and
    heading the vehicle should have at each interval start are predicted with highway-env's
    model instead of measured (for open-loop tracking tests)."""
    commands = []
    for k in range(steps):
        cmd = command_for_interval(xi, k * dt, dt, speed=speed, heading=heading, length=length,
                                   a_max=a_max, steer_max=steer_max, basis_config=basis_config)
        beta = np.arctan(0.5 * np.tan(cmd.steering))
        v_mean = max(speed + 0.5 * cmd.acceleration * dt, 0.0)
        heading = heading + v_mean * dt * np.sin(beta) / (0.5 * length)
        speed = speed + cmd.acceleration * dt
        commands.append(cmd)
    return commands
