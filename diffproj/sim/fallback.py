"""Infeasible starts: plan or brake straight, whichever the selection's rule calls safer.

When a neighbour is already inside the ego's collision ellipse at t = 0 (or another
constraint is violated at the pinned start), no trajectory has zero residual. The projection
still returns its least-violating candidate; the alternative is the fallback, braking straight
at a_max to a stop. Both are scored with the selection's meta-cost

    c_m = c_res + speed_weight * ||xd - v_des||,

c_res evaluated exactly as the projection does (``diffproj.projection.problem.violation``: the
norms of the obstacle, speed, acceleration and lane residuals over the horizon's samples), and with the
first predicted contact with a car and the near clearance (``safety.danger``). Under the ``safe``
rule the later contact wins (``brake_is_safer``, the order of ``selection.select``); under
``meta-cost`` the lower meta-cost. NumPy only, so it costs well under a millisecond per step.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import numpy as np

from ..basis import evaluate_axes
from ..basis import make_basis as _make_basis
from ..config import PlannerConfig
from ..obstacles import predict_obstacles
from ..safety import danger

make_basis = functools.lru_cache(maxsize=8)(_make_basis)


class Scored(NamedTuple):
    residual: float  # c_res, m (norm over the horizon's samples)
    meta_cost: float  # c_res + speed_weight * ||xd - v_des||
    contact: float = math.inf  # s: first predicted contact with a car (``safety.danger``)
    near_clearance: float = math.inf  # m: least clearance to the cars over the first 2 s


def brake_is_safer(brake: Scored, plan: Scored, config: PlannerConfig) -> bool:
    """Whether braking straight beats the plan, by the selection's rule (``selection.select``):
    ``safe`` prefers the later first predicted contact; at equal ones, the lower residual when
    neither makes contact, else the larger near clearance, then the lower residual.
    ``meta-cost``: the lower meta-cost."""
    if config.selection.rule != "safe":
        return brake.meta_cost < plan.meta_cost
    if brake.contact != plan.contact:
        return brake.contact > plan.contact
    if math.isfinite(brake.contact) and brake.near_clearance != plan.near_clearance:
        return brake.near_clearance > plan.near_clearance
    return brake.residual < plan.residual


def residual_norms(pos, vel, acc, scene, proj, t) -> tuple[float, float, float, float]:
    """(obstacle, velocity, acceleration, lane) residual norms in m of samples pos/vel/acc
    (2, num) at times t (num,) s, as the projection defines them (ProjectionConfig ``proj``)."""
    obs = np.asarray(scene.obstacles, dtype=np.float64)
    mask = np.asarray(scene.mask, dtype=np.float64) > 0
    ox, oy = predict_obstacles(obs, t)
    wc, ws = pos[0][None, :] - ox, pos[1][None, :] - oy
    r = np.hypot(wc / proj.problem.ellipse_a, ws / proj.problem.ellipse_b)
    with np.errstate(divide="ignore", invalid="ignore"):
        push = np.where(r > 1e-6, np.maximum(1.0 / np.where(r > 1e-6, r, 1.0) - 1.0, 0.0), 0.0)
    rx = np.where(r > 1e-6, -wc * push, wc - proj.problem.ellipse_a)
    ry = np.where(r > 1e-6, -ws * push, ws)
    obstacle = float(np.sqrt(np.sum(mask[:, None] * (rx * rx + ry * ry))))
    speed = np.hypot(vel[0], vel[1])
    velocity = float(np.sqrt(np.sum(np.maximum(speed - proj.problem.v_max, 0.0) ** 2 + np.maximum(proj.problem.v_min - speed, 0.0) ** 2)))
    acceleration = float(np.sqrt(np.sum(np.maximum(np.hypot(acc[0], acc[1]) - proj.problem.a_max, 0.0) ** 2)))
    lower, upper = np.asarray(scene.lanes, dtype=np.float64)
    lane = float(np.sqrt(np.sum(np.maximum(pos[1] - upper, 0.0) ** 2 + np.maximum(lower - pos[1], 0.0) ** 2)))
    return obstacle, velocity, acceleration, lane


def _score(pos, vel, acc, scene, config: PlannerConfig, t) -> Scored:
    residual = float(sum(residual_norms(pos, vel, acc, scene, config.projection, t)))
    v_des = float(np.asarray(scene.v_des))
    cost = residual + config.selection.speed_weight * float(np.sqrt(np.sum((vel[0] - v_des) ** 2)))
    contact, near = danger(pos[0], pos[1], np.asarray(t, dtype=np.float64),
                           np.asarray(scene.obstacles, dtype=np.float64), np.asarray(scene.mask), config.selection)
    return Scored(residual=residual, meta_cost=cost, contact=float(contact), near_clearance=float(near))


def score_plan(xi, scene, config: PlannerConfig) -> Scored:
    """Meta-cost of trajectory coefficients xi (2n,) in ``scene``."""
    basis = make_basis(config.basis)
    xi = np.asarray(xi, dtype=np.float64)
    pos, vel, acc = (np.stack(evaluate_axes(xi, M)) for M in (basis.W, basis.Wd, basis.Wdd))
    return _score(pos, vel, acc, scene, config, basis.t)


def brake_samples(scene, a_max: float, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positions, velocities, accelerations (2, num) of braking at a_max along the current
    direction of travel until standing (the fallback command held step after step)."""
    vx, vy = float(scene.ego[0]), float(scene.ego[1])
    v0 = float(np.hypot(vx, vy))
    u = np.array([vx, vy]) / v0 if v0 > 1e-9 else np.array([1.0, 0.0])
    t = np.asarray(t, dtype=np.float64)
    t_stop = v0 / a_max
    moving = t < t_stop
    tm = np.minimum(t, t_stop)
    s = v0 * tm - 0.5 * a_max * tm * tm
    v = np.where(moving, v0 - a_max * t, 0.0)
    a = np.where(moving, -a_max, 0.0)
    return u[:, None] * s[None], u[:, None] * v[None], u[:, None] * a[None]


def score_brake(scene, config: PlannerConfig) -> Scored:
    """Meta-cost of braking straight at a_max in ``scene``."""
    basis = make_basis(config.basis)
    pos, vel, acc = brake_samples(scene, config.projection.problem.a_max, basis.t)
    return _score(pos, vel, acc, scene, config, basis.t)
