"""MPC-Grid: behavioural inputs from a fixed speed x lateral-offset grid.

The published grid is 20 speeds in v_des +- 16 m/s by 50 offsets across the lane bounds,
held constant over the four segments (batch 1000); other batch sizes keep that 2 : 5 split.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..behaviour import default_grid
from ..scene import Scene
from .base import ProjectionPlanner, StepContext


class GridPlanner(ProjectionPlanner):
    name = "grid"
    speed_span = 16.0  # m/s either side of v_des

    def anchors(self, scene: Scene, context: StepContext) -> np.ndarray:
        p = default_grid(scene, self.batch, speed_span=self.speed_span, config=self.config.behaviour)
        p[:, : self.config.behaviour.num_segments] = np.clip(
            p[:, : self.config.behaviour.num_segments], 0.0, self.config.projection.v_max)
        return np.asarray(self.planner.qp.solve(p, np.asarray(scene.ego, np.float64)))

    def describe(self) -> dict[str, Any]:
        return super().describe() | {"speed_span_mps": self.speed_span}
