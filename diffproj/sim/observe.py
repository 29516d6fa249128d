"""Scenes straight from a highway-env road: the ego and its 10 nearest neighbours.

The road is straight and runs along +x, so the road frame is the world frame shifted to the
ego: neighbour positions are relative to the ego, velocities are absolute (m/s). Fewer than
``max_obstacles`` neighbours leave masked zero slots (never a copy of another vehicle).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..scene import Scene
from .config import SimConfig


class Observed(NamedTuple):
    scene: Scene  # float64 NumPy arrays
    ego_position: np.ndarray  # (2,) world position of the ego centre, m
    ego_heading: float  # rad, the vehicle body's heading
    lane_bounds: np.ndarray  # (2,) world y bounds for the ego centre, m
    neighbours: tuple  # the highway-env vehicles in the obstacle slots, nearest first


def motion_direction(vehicle) -> float:
    """Direction of travel in rad: highway-env moves a vehicle along heading + slip angle
    beta = atan(tan(steering) / 2), so this is what a planner must start from."""
    action = getattr(vehicle, "action", None) or {}
    steering = float(action.get("steering", 0.0))
    return float(vehicle.heading) + float(np.arctan(0.5 * np.tan(steering)))


def road_lane_bounds(road, vehicle, *, width: float, margin: float) -> np.ndarray:
    """World y interval for the centre of a vehicle of ``width`` m that keeps all of its body
    (plus ``margin``) on the paved lanes of the straight road ``vehicle`` drives on."""
    lanes = road.network.all_side_lanes(vehicle.lane_index)
    edges = []
    for lane_index in lanes:
        lane = road.network.get_lane(lane_index)
        centre = float(lane.position(0.0, 0.0)[1])
        half = 0.5 * float(lane.width_at(0.0))
        edges += [centre - half, centre + half]
    return np.array([min(edges) + 0.5 * width + margin, max(edges) - 0.5 * width - margin])


def observe(env, sim: SimConfig, *, max_obstacles: int = 10, ego_acceleration=(0.0, 0.0)) -> Observed:
    """Scene for the ego of ``env`` (a highway-env env or its ``unwrapped``).

    ``ego_acceleration`` (2,) m/s^2 in the road frame is the acceleration the ego is under
    (highway-env does not store it; the episode runner passes what it commanded).
    """
    env = getattr(env, "unwrapped", env)
    road, ego = env.road, env.vehicle
    position = np.asarray(ego.position, dtype=np.float64)
    direction = motion_direction(ego)
    speed = float(ego.speed)
    ego_state = [speed * np.cos(direction), speed * np.sin(direction),
                 float(ego_acceleration[0]), float(ego_acceleration[1])]
    others = [v for v in road.vehicles if v is not ego]
    dist = [float(np.hypot(*(np.asarray(v.position) - position))) for v in others]
    order = np.argsort(dist, kind="stable")[:max_obstacles]
    chosen = tuple(others[i] for i in order)
    obstacles = np.zeros((max_obstacles, 4))
    mask = np.zeros(max_obstacles)
    for slot, v in enumerate(chosen):
        rel = np.asarray(v.position, dtype=np.float64) - position
        vel = np.asarray(v.velocity, dtype=np.float64)
        obstacles[slot] = [rel[0], rel[1], vel[0], vel[1]]
        mask[slot] = 1.0
    bounds = road_lane_bounds(road, ego, width=float(ego.WIDTH), margin=sim.lane_margin)
    scene = Scene(ego=np.asarray(ego_state, dtype=np.float64), lanes=bounds - position[1],
                  obstacles=obstacles, mask=mask, v_des=np.asarray(sim.v_des, dtype=np.float64))
    return Observed(scene=scene, ego_position=position, ego_heading=float(ego.heading),
                    lane_bounds=bounds, neighbours=chosen)
