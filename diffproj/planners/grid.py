"""MPC-Grid: behavioural inputs from a fixed speed x lateral-offset grid.

The published grid is 20 speeds in v_des +- 16 m/s by 50 offsets across the lane bounds,
held constant over the four segments (batch 1000); other batch sizes keep that 2 : 5 split.
The ``road`` sampler (the default) spans the speeds 0 to v_max instead, so that the grid also
holds samples that stop or follow a slow queue (``behaviour.road_grid``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from ..behaviour import clip_behaviour, grid_inputs
from ..config import PlannerConfig, ConfigMixin, unit_field
from ..scene import Scene
from .base import ProjectionPlanner, Proposal, StepContext


@dataclass(frozen=True)
class GridConfig(ConfigMixin):
    sampler: str = unit_field("road", "-", "'road': speeds 0 to v_max; 'published': v_des +- speed_span")
    speed_span: float = unit_field(16.0, "m/s", "the published grid's speeds span v_des +- this")
    warm_start: bool = unit_field(False, "-", "replace one sample by the shifted previous plan")


class GridPlanner(ProjectionPlanner):
    name = "grid"

    def __init__(self, config: PlannerConfig, batch: int, *, dtype: str = "float32",
                 grid: GridConfig = GridConfig()) -> None:
        super().__init__(config, batch, dtype=dtype, warm_start=grid.warm_start)
        self.grid = grid
        self.speed_span = grid.speed_span

    def anchors(self, scene: Scene, context: StepContext) -> Proposal:
        p = grid_inputs(scene, self.batch, self.grid.sampler, self.config.projection.problem.v_max,
                        speed_span=self.speed_span, config=self.config.behaviour)
        p = clip_behaviour(p, scene.lanes, self.config.projection.problem.v_max, self.config.behaviour.num_segments)
        # the QP runs inside the planning step's jit (ProjectionPlanner.plan, _plan_behaviour_jit)
        return Proposal(xi_star=None, behaviour=p)

    def describe(self) -> dict[str, Any]:
        return super().describe() | {"sampler": self.grid.sampler, "speed_span_mps": self.speed_span}
