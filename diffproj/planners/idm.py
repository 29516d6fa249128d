"""``idm``: highway-env's own IDM/MOBIL driver as the ego, a sanity anchor for the planners.

The ego is replaced after reset by an upstream ``IDMVehicle`` at the same pose and speed
(IDM for the speed, aiming at v_des; MOBIL for lane changes, with upstream's parameters), so
it meets exactly the traffic the other planners meet on the same seed. highway-env then
drives it itself: the episode runner skips planning and commands for this planner.
"""

from __future__ import annotations

from typing import Any, ClassVar

from ..config import PlannerConfig
from .base import MotionPlanner, PlanOutput, StepContext


class IDMPlanner(MotionPlanner):
    """The ego driven by highway-env's IDM (longitudinal) and MOBIL (lane changes)."""

    name: ClassVar[str] = "idm"
    drives_itself: ClassVar[bool] = True

    def __init__(self, config: PlannerConfig, batch: int = 1, *, dtype: str = "float32") -> None:
        super().__init__(config, max(int(batch), 1), dtype=dtype)

    @property
    def target_speed(self) -> float:
        """m/s the IDM aims at: the v_des every planner is given."""
        return float(self.config.selection.v_des)

    def take_over(self, env) -> Any:
        """Swap the ego of ``env`` (a highway-env env or its ``unwrapped``) for an IDM vehicle."""
        from highway_env.vehicle.behavior import IDMVehicle

        env = getattr(env, "unwrapped", env)
        old = env.vehicle
        new = IDMVehicle(env.road, old.position.copy(), heading=float(old.heading), speed=float(old.speed),
                         target_lane_index=old.lane_index, target_speed=self.target_speed)
        new.diffproj_id = getattr(old, "diffproj_id", 0)
        env.road.vehicles[env.road.vehicles.index(old)] = new
        env.controlled_vehicles[env.controlled_vehicles.index(old)] = new
        return new

    def plan(self, scene, context: StepContext) -> PlanOutput:
        raise RuntimeError("the idm planner is driven by highway-env itself (take_over), it does not plan")

    def warm_up(self) -> None:
        """Nothing to compile."""

    def describe(self) -> dict[str, Any]:
        return {"name": self.name, "target_speed": self.target_speed, "model": "highway_env IDMVehicle (IDM + MOBIL)"}
