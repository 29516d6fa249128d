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


def rank_vehicles(rel, vel, ego_velocity, sim: SimConfig, ellipse=(1.0, 1.0)) -> np.ndarray:
    """Order (nearest first) in which the vehicles at positions ``rel`` (N, 2) m (ego-relative)
    with velocities ``vel`` (N, 2) m/s fill the obstacle slots.

    ``sim.obstacle_ranking``: ``distance`` ranks by the distance now (the published code);
    ``approach`` by the least distance in the collision ellipse's metric (semi-axes ``ellipse``)
    over the next ``sim.ranking_horizon`` s, both moving at constant velocity, so that a stopped
    car far ahead of a fast ego outranks a car keeping pace beside it."""
    rel = np.asarray(rel, dtype=np.float64).reshape(-1, 2)
    if sim.obstacle_ranking == "distance":
        return np.argsort(np.hypot(rel[:, 0], rel[:, 1]), kind="stable")
    w = np.asarray(vel, dtype=np.float64).reshape(-1, 2) - np.asarray(ego_velocity, dtype=np.float64)[None]
    scale = np.asarray(ellipse, dtype=np.float64)[None]
    p, w = rel / scale, w / scale
    tau = np.clip(-np.sum(p * w, axis=1) / np.maximum(np.sum(w * w, axis=1), 1e-12), 0.0, sim.ranking_horizon)
    closest = np.hypot(*(p + w * tau[:, None]).T)
    return np.lexsort((np.hypot(rel[:, 0], rel[:, 1]), closest))


class Predictor:
    """Turns each neighbour's observed state into the constant-velocity state the planners
    predict from (``sim.prediction``), remembering the velocities of the step before:

    - ``constant-velocity``: as observed (the published model);
    - ``lane-following``: the lateral velocity set to 0 (cars keep their lane);
    - ``braking``: a car that slowed since the last step (by more than ``sim.braking_threshold``
      m/s^2) gets, along the road, the mean velocity of braking on at that rate (to a stop) over
      the next ``sim.braking_horizon`` s, so that it is predicted where it will be then;
    - ``braking-lane``: both.
    """

    def __init__(self, sim: SimConfig, dt: float) -> None:
        self.sim, self.dt = sim, float(dt)
        self.previous: dict[int, np.ndarray] = {}

    def __call__(self, vehicle_id: int, vel) -> np.ndarray:
        vel = np.asarray(vel, dtype=np.float64).copy()
        observed = vel.copy()
        kind = self.sim.prediction
        if kind in ("braking", "braking-lane") and vehicle_id in self.previous:
            accel = (vel[0] - self.previous[vehicle_id][0]) / self.dt
            if accel < -self.sim.braking_threshold and vel[0] > 0.0:
                horizon = min(self.sim.braking_horizon, vel[0] / -accel)  # s until it stands
                travelled = vel[0] * horizon + 0.5 * accel * horizon * horizon
                vel[0] = travelled / self.sim.braking_horizon
        if kind in ("lane-following", "braking-lane"):
            vel[1] = 0.0
        self.previous[vehicle_id] = observed
        return vel


def observe(env, sim: SimConfig, *, max_obstacles: int = 10, ego_acceleration=(0.0, 0.0),
            predictor: Predictor | None = None, ellipse=(1.0, 1.0)) -> Observed:
    """Scene for the ego of ``env`` (a highway-env env or its ``unwrapped``).

    ``ego_acceleration`` (2,) m/s^2 in the road frame is the acceleration the ego is under
    (highway-env does not store it; the episode runner passes what it commanded). The slots are
    filled in the order of ``rank_vehicles`` (``ellipse``: the collision ellipse's semi-axes, m),
    and each car's velocity is the one ``predictor`` gives (None: as observed).
    """
    env = getattr(env, "unwrapped", env)
    road, ego = env.road, env.vehicle
    position = np.asarray(ego.position, dtype=np.float64)
    direction = motion_direction(ego)
    speed = float(ego.speed)
    ego_state = [speed * np.cos(direction), speed * np.sin(direction),
                 float(ego_acceleration[0]), float(ego_acceleration[1])]
    others = [v for v in road.vehicles if v is not ego]
    rel = np.array([np.asarray(v.position, dtype=np.float64) - position for v in others]).reshape(-1, 2)
    vel = np.array([np.asarray(v.velocity, dtype=np.float64) for v in others]).reshape(-1, 2)
    order = rank_vehicles(rel, vel, ego_state[:2], sim, ellipse)[:max_obstacles]
    chosen = tuple(others[i] for i in order)
    obstacles = np.zeros((max_obstacles, 4))
    mask = np.zeros(max_obstacles)
    for slot, i in enumerate(order):
        v = vel[i] if predictor is None else predictor(int(getattr(others[i], "diffproj_id", -1)), vel[i])
        obstacles[slot] = [rel[i, 0], rel[i, 1], v[0], v[1]]
        mask[slot] = 1.0
    bounds = road_lane_bounds(road, ego, width=float(ego.WIDTH), margin=sim.lane_margin)
    scene = Scene(ego=np.asarray(ego_state, dtype=np.float64), lanes=bounds - position[1],
                  obstacles=obstacles, mask=mask, v_des=np.asarray(sim.v_des, dtype=np.float64))
    return Observed(scene=scene, ego_position=position, ego_heading=float(ego.heading),
                    lane_bounds=bounds, neighbours=chosen)
