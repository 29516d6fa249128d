"""highway-env environments, used as the upstream package (subclasses, no fork).

``ContactHighwayEnv`` is upstream ``HighwayEnv`` with one change: its road is a
``collisions.ContactRoad``, which logs every contact where highway-env flags it, and every
vehicle gets a ``diffproj_id`` (its index at reset; the ego is 0). It is registered as
``diffproj/highway-upstream-v0`` and drives plain upstream traffic (``--traffic upstream``).

``ProtocolHighwayEnv`` adds the paper's traffic: the lane speed limit sets the other
vehicles' spawn speeds (highway-env draws them in 0.7-0.8 x the limit, so 15 m/s gives
10.5-12 m/s), the ego starts at ``ego_initial_speed``, and after upstream's spawn every
vehicle, the ego included, is moved forward where needed so that each same-lane bumper-to-
bumper gap is at least ``min_spawn_gap`` m (``respace``; 0 keeps upstream's spawn, whose
gaps at density 3 are 4-5 m centre to centre for 5 m cars, i.e. overlapping). It is
registered as ``diffproj/highway-protocol-v0``.
"""

from __future__ import annotations

import gymnasium
import highway_env  # noqa: F401  (registers the upstream environments)
import numpy as np
from highway_env.envs.highway_env import HighwayEnv
from highway_env.road.road import RoadNetwork

from .collisions import ContactRoad
from .config import SimConfig

PROTOCOL_ENV_ID = "diffproj/highway-protocol-v0"
UPSTREAM_ENV_ID = "diffproj/highway-upstream-v0"
UPSTREAM_SPEED_LIMIT = 30.0  # m/s, what upstream HighwayEnv gives its lanes


def number_vehicles(road) -> None:
    """Give every vehicle its ``diffproj_id``: its index in ``road.vehicles`` (ego first)."""
    for i, vehicle in enumerate(road.vehicles):
        vehicle.diffproj_id = i


def respace(road, min_gap: float) -> int:
    """Move vehicles forward along their lane, rearmost first, until every same-lane bumper-
    to-bumper gap is >= ``min_gap`` m; returns how many were moved. Lanes are independent
    (a car is only ever pushed by the one behind it in its own lane), so one pass suffices."""
    by_lane: dict = {}
    for vehicle in road.vehicles:
        by_lane.setdefault(vehicle.lane_index, []).append(vehicle)
    moved = 0
    for lane_index, vehicles in by_lane.items():
        lane = road.network.get_lane(lane_index)
        coords = [lane.local_coordinates(v.position) for v in vehicles]
        order = sorted(range(len(vehicles)), key=lambda i: coords[i][0])
        previous, previous_s = None, None
        for i in order:
            vehicle, (s, r) = vehicles[i], coords[i]
            if previous is not None:
                needed = previous_s + 0.5 * (previous.LENGTH + vehicle.LENGTH) + min_gap
                if s < needed:
                    s = needed
                    vehicle.position = np.asarray(lane.position(s, r), dtype=np.float64)
                    vehicle.on_state_update()
                    moved += 1
            previous, previous_s = vehicle, s
    return moved


class ContactHighwayEnv(HighwayEnv):
    """Upstream highway whose road logs contacts (``ContactRoad``) and numbers its vehicles."""

    def _lane_speed_limit(self) -> float:
        return UPSTREAM_SPEED_LIMIT

    def define_spaces(self) -> None:
        """Upstream's spaces, with an observation that is all zeros: diffproj reads the road
        itself (``sim.observe``), and highway-env's Kinematics observation, which sorts every
        vehicle by distance at each step, took about a fifth of an episode's time. The traffic,
        the rewards and the termination do not depend on it."""
        super().define_spaces()
        blank = np.zeros(self.observation_space.shape, dtype=self.observation_space.dtype)
        self.observation_type.observe = lambda: blank.copy()

    def _create_road(self) -> None:
        network = RoadNetwork.straight_road_network(self.config["lanes_count"],
                                                    speed_limit=self._lane_speed_limit())
        self.road = ContactRoad(network=network, np_random=self.np_random,
                                record_history=self.config["show_trajectories"],
                                neighbour_vehicles_connected_lanes=self.config["neighbour_vehicles_connected_lanes"])

    def _create_vehicles(self) -> None:
        super()._create_vehicles()
        number_vehicles(self.road)


class ProtocolHighwayEnv(ContactHighwayEnv):
    """The paper's traffic: speed limit, ego start speed, and re-spaced spawn."""

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update({"speed_limit": 15.0, "ego_initial_speed": 8.0, "min_spawn_gap": 5.0})
        return config

    def _lane_speed_limit(self) -> float:
        return float(self.config["speed_limit"])

    def _create_vehicles(self) -> None:
        super()._create_vehicles()
        for vehicle in self.controlled_vehicles:
            vehicle.speed = float(self.config["ego_initial_speed"])
        gap = float(self.config["min_spawn_gap"])
        self.respaced_vehicles = respace(self.road, gap) if gap > 0 else 0


for _id, _cls in ((PROTOCOL_ENV_ID, "ProtocolHighwayEnv"), (UPSTREAM_ENV_ID, "ContactHighwayEnv")):
    if _id not in gymnasium.registry:
        gymnasium.register(id=_id, entry_point=f"{__name__}:{_cls}")


def env_config(sim: SimConfig, *, a_max: float, steer_max: float, render: bool = False) -> dict:
    """highway-env config dict for ``sim``; the continuous action ranges are exactly the
    limits the controller clips to, so highway-env's own clipping never changes a command."""
    config = {
        "observation": {"type": "Kinematics", "vehicles_count": 2},
        "action": {"type": "ContinuousAction", "acceleration_range": [-a_max, a_max],
                   "steering_range": [-steer_max, steer_max], "clip": True},
        "lanes_count": sim.lanes,
        "vehicles_count": sim.vehicles_count,
        "vehicles_density": sim.vehicles_density,
        "duration": sim.duration,
        "simulation_frequency": sim.simulation_frequency,
        "policy_frequency": sim.policy_frequency,
        "ego_spacing": sim.ego_spacing,
        "offroad_terminal": False,
        "offscreen_rendering": True,
        "render_agent": False,
    }
    if render:
        config.update({"screen_width": 900, "screen_height": 300, "scaling": 5.0,
                       "centering_position": [0.3, 0.5]})
    if sim.traffic == "protocol":
        config.update({"speed_limit": sim.speed_limit, "ego_initial_speed": sim.ego_initial_speed,
                       "min_spawn_gap": sim.min_spawn_gap})
    return config


def make_env(sim: SimConfig, *, a_max: float, steer_max: float, render: bool = False):
    """A fresh environment for ``sim`` (call ``reset(seed=...)`` before use)."""
    env_id = PROTOCOL_ENV_ID if sim.traffic == "protocol" else UPSTREAM_ENV_ID
    return gymnasium.make(env_id, config=env_config(sim, a_max=a_max, steer_max=steer_max, render=render),
                          render_mode="rgb_array" if render else None, disable_env_checker=True)
