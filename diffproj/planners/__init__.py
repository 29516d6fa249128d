"""Driving planners behind one interface (``MotionPlanner``) and a name registry."""

from __future__ import annotations

from ..config import PlannerConfig
from .base import MotionPlanner, PlanOutput, ProjectionPlanner, StepContext
from .batch_mpc import BatchMPCPlanner
from .grid import GridPlanner
from .mppi import MPPIConfig, MPPIPlanner

PLANNER_NAMES = ("grid", "batch", "mppi")


def make_planner(name: str, config: PlannerConfig, batch: int, *, mppi_iterations: int = 10,
                 dtype: str = "float32") -> MotionPlanner:
    """The planner called ``name`` on the command line."""
    if name == "grid":
        return GridPlanner(config, batch, dtype=dtype)
    if name == "batch":
        return BatchMPCPlanner(config, batch, dtype=dtype)
    if name == "mppi":
        return MPPIPlanner(config, batch, dtype=dtype, mppi=MPPIConfig(iterations=mppi_iterations))
    raise ValueError(f"unknown planner {name!r}; known planners are {list(PLANNER_NAMES)} "
                     "(the learned planners 'supervised' and 'self-supervised' are not available yet)")


__all__ = ["MotionPlanner", "PlanOutput", "ProjectionPlanner", "StepContext", "GridPlanner",
           "BatchMPCPlanner", "MPPIPlanner", "MPPIConfig", "make_planner", "PLANNER_NAMES"]
