"""highway-env environments, used as the upstream package.

``ProtocolHighwayEnv`` subclasses upstream ``HighwayEnv`` for the paper's traffic: the lane
speed limit sets the other vehicles' spawn speeds (highway-env draws them in 0.7-0.8 x the
limit, so 15 m/s gives 10.5-12 m/s) and the ego starts at ``ego_initial_speed``. It is
registered under this project's own id, ``diffproj/highway-protocol-v0``; plain upstream
traffic uses upstream ``highway-v0`` unchanged.
"""

from __future__ import annotations

import gymnasium
import highway_env  # noqa: F401  (registers the upstream environments)
from highway_env.envs.highway_env import HighwayEnv
from highway_env.road.road import Road, RoadNetwork

from .config import SimConfig

PROTOCOL_ENV_ID = "diffproj/highway-protocol-v0"
UPSTREAM_ENV_ID = "highway-v0"


class ProtocolHighwayEnv(HighwayEnv):
    """Upstream highway with a configurable speed limit and ego start speed."""

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update({"speed_limit": 15.0, "ego_initial_speed": 8.0})
        return config

    def _create_road(self) -> None:
        network = RoadNetwork.straight_road_network(self.config["lanes_count"],
                                                    speed_limit=self.config["speed_limit"])
        self.road = Road(network=network, np_random=self.np_random,
                         record_history=self.config["show_trajectories"],
                         neighbour_vehicles_connected_lanes=self.config["neighbour_vehicles_connected_lanes"])

    def _create_vehicles(self) -> None:
        super()._create_vehicles()
        for vehicle in self.controlled_vehicles:
            vehicle.speed = float(self.config["ego_initial_speed"])


if PROTOCOL_ENV_ID not in gymnasium.registry:
    gymnasium.register(id=PROTOCOL_ENV_ID, entry_point=f"{__name__}:ProtocolHighwayEnv")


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
        config.update({"speed_limit": sim.speed_limit, "ego_initial_speed": sim.ego_initial_speed})
    return config


def make_env(sim: SimConfig, *, a_max: float, steer_max: float, render: bool = False):
    """A fresh environment for ``sim`` (call ``reset(seed=...)`` before use)."""
    env_id = PROTOCOL_ENV_ID if sim.traffic == "protocol" else UPSTREAM_ENV_ID
    return gymnasium.make(env_id, config=env_config(sim, a_max=a_max, steer_max=steer_max, render=render),
                          render_mode="rgb_array" if render else None, disable_env_checker=True)
