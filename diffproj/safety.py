"""Safety in the planning step: candidates every batch gets, and predicted contacts.

``safety_behaviours`` gives the behavioural inputs (S, 2m) that a planning step puts into its
batch whatever the sampler: keep the current lane and follow the car ahead at its speed, follow
it a little slower, and stop in the lane (``SafetyConfig``). They make a feasible plan available
where the sampler has none, e.g. in a queue slower than the grid's lowest speed.

``danger`` gives, for a trajectory against the predicted cars, the time of the first contact (the
two bodies' axis-aligned boxes closer than ``SelectionConfig.contact_margin``) and the least
clearance over the first 2 s. It orders the samples when no sample is feasible
(``selection.select``) and the plan against braking at an infeasible start (``sim.fallback``): a
later contact is safer, and at equal contact times the larger near clearance. It is written with
array operations only, so NumPy inputs give NumPy outputs and JAX inputs JAX outputs.
"""

from __future__ import annotations

import numpy as np

from .config import BehaviourConfig, SafetyConfig, SelectionConfig
from .obstacles import predict_obstacles
from .scene import Scene

#: the safety candidates' names, in the order of their rows (``safety_behaviours``)
SAFETY_KINDS = ("safety-follow", "safety-slower", "safety-stop")
assert len(SAFETY_KINDS) == SafetyConfig.count


def safety_rows(batch: int, count: int = SafetyConfig.count) -> range:
    """The rows B - 1 - S .. B - 2 that S safety candidates take in a planning step's batch of
    B rows (the last row is the warm start's); empty when the batch has fewer than S + 2 rows."""
    return range(batch - 1 - count, batch - 1) if batch >= count + 2 else range(0)


def lane_centres(lanes, config: SafetyConfig = SafetyConfig()) -> np.ndarray:
    """(L,) lateral positions (m, ego-relative) of the lane centres of a road whose lane bounds for
    the ego centre are ``lanes`` = [lower, upper] (the road edges moved in by ``bound_inset``)."""
    lower, upper = (float(v) for v in np.asarray(lanes, dtype=np.float64))
    left_edge = lower - config.bound_inset
    width = upper - lower + 2.0 * config.bound_inset
    count = max(1, int(round(width / config.lane_width)))
    return left_edge + config.lane_width * (np.arange(count) + 0.5) * (width / (count * config.lane_width))


def lead_vehicle(scene: Scene, lane_y: float, config: SafetyConfig = SafetyConfig()) -> int | None:
    """Slot of the nearest car ahead of the ego (centre ahead) within ``follow_range`` whose
    centre is in the lane centred at ``lane_y`` (m, ego-relative), or None."""
    obs = np.asarray(scene.obstacles, dtype=np.float64)
    mask = np.asarray(scene.mask) > 0
    ahead = mask & (obs[:, 0] > 0.0) & (obs[:, 0] <= config.follow_range) & \
        (np.abs(obs[:, 1] - lane_y) < 0.5 * config.lane_width)
    if not ahead.any():
        return None
    slots = np.flatnonzero(ahead)
    return int(slots[np.argmin(obs[slots, 0])])


def safety_behaviours(scene: Scene, config: SafetyConfig = SafetyConfig(),
                      behaviour: BehaviourConfig = BehaviourConfig()) -> np.ndarray:
    """(``SafetyConfig.count``, 2m) float64 inputs, each constant over the segments, all in the
    lane nearest the ego: follow the car ahead at its speed (no car: hold the current speed, at
    most v_des), follow ``slower`` m/s slower, and stop."""
    centres = lane_centres(scene.lanes, config)
    lane_y = float(centres[np.argmin(np.abs(centres))])
    ego = np.asarray(scene.ego, dtype=np.float64)
    v_des = float(np.asarray(scene.v_des))
    lead = lead_vehicle(scene, lane_y, config)
    if lead is None:
        follow = min(float(np.hypot(ego[0], ego[1])), v_des)
    else:
        follow = max(0.0, float(np.asarray(scene.obstacles)[lead, 2]))
    speeds = np.array([follow, max(0.0, follow - config.slower), 0.0])
    m = behaviour.num_segments
    return np.concatenate([np.repeat(speeds[:, None], m, 1), np.full((speeds.size, m), lane_y)], axis=1)


#: s: the near horizon over which the least clearance breaks ties between equal contact times
NEAR_HORIZON = 2.0


def clearances(x, y, t, obstacles, mask, config: SelectionConfig = SelectionConfig()):
    """Least box clearance (m) to the predicted cars at each sample time, (..., num).

    ``x``, ``y`` (..., num) ego positions (m, ego-relative) at the sample times ``t`` (num,);
    ``obstacles`` (K, 4) [x, y, vx, vy] and ``mask`` (K,) as in a ``Scene``, predicted at
    constant velocity (``predict_obstacles``). The clearance to one car is the larger of the
    gaps along x and along y between the two axis-aligned bodies (the road is straight),
    ``max(|dx| - contact_length, |dy| - contact_width)``: negative when they overlap. Masked
    slots count as infinitely far."""
    xp = np if isinstance(x, np.ndarray) else _jnp()
    ox, oy = predict_obstacles(obstacles, t)  # (K, num)
    gap = xp.maximum(xp.abs(x[..., None, :] - ox) - config.contact_length,
                     xp.abs(y[..., None, :] - oy) - config.contact_width)
    return xp.min(xp.where(mask[:, None] > 0, gap, xp.inf), axis=-2)


def danger(x, y, t, obstacles, mask, config: SelectionConfig = SelectionConfig()):
    """(first contact time s, +inf if none before ``contact_horizon``; least clearance m over the
    first ``NEAR_HORIZON`` s) of trajectories (..., num): contact is a clearance below
    ``contact_margin``. A later contact is safer; contacts from ``contact_horizon`` on count as
    none (the plan is made again long before, and the residual decides between such plans); at
    equal contact times (e.g. a car already too close at t = 0), the larger near clearance."""
    xp = np if isinstance(x, np.ndarray) else _jnp()
    gap = clearances(x, y, t, obstacles, mask, config)
    soon = (gap < config.contact_margin) & (t < config.contact_horizon)
    contact = xp.min(xp.where(soon, t, xp.inf), axis=-1)
    near = xp.min(xp.where(t <= NEAR_HORIZON + 1e-9, gap, xp.inf), axis=-1)
    return contact, near


def headway_kept(x, y, vx, t, obstacles, mask, config: SelectionConfig = SelectionConfig()):
    """Whether trajectories (..., num) keep a time headway to the predicted cars ahead over the
    first ``config.headway_horizon`` s: wherever a car's body overlaps the ego's laterally
    (|dy| < contact_width + contact_margin) and it is ahead, the bumper gap is at least
    ``config.headway`` x the ego's forward speed ``vx`` (..., num) m/s. Returns (...,) bools."""
    xp = np if isinstance(x, np.ndarray) else _jnp()
    ox, oy = predict_obstacles(obstacles, t)  # (K, num)
    dx = ox - x[..., None, :]
    beside = xp.abs(oy - y[..., None, :]) < config.contact_width + config.contact_margin
    ahead = dx > 0.0
    short = dx - config.contact_length < config.headway * xp.maximum(vx, 0.0)[..., None, :]
    near = (t <= config.headway_horizon + 1e-9)
    bad = beside & ahead & short & (mask[:, None] > 0) & near
    return ~xp.any(bad, axis=(-2, -1))


def first_contact_time(x, y, t, obstacles, mask, config: SelectionConfig = SelectionConfig()):
    """Time (s) at which trajectories (..., num) first come closer to a predicted car than
    ``contact_margin`` (``danger``), +inf if not before ``contact_horizon``. Returns (...,)."""
    return danger(x, y, t, obstacles, mask, config)[0]


def _jnp():
    import jax.numpy as jnp

    return jnp
