"""What defines a driving run's results, and the planner configuration it gives each road.

``BenchSettings`` is shared by ``diffproj bench`` (episodes of any planner) and ``diffproj
collect`` (episodes of the CEM expert); it is stored in their output directories, and its
fingerprint guards a resumed run against mixing settings.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from typing import Any

from ..config import PlannerConfig
from .config import Preset, SimConfig, projection_for


@dataclass(frozen=True)
class BenchSettings:
    """What defines a benchmark run's results (stored in ``run.json``)."""

    preset: Preset
    traffic: str = "protocol"
    batch: int | None = None  # None: the preset's
    iterations: int | None = None
    duration: float | None = None  # s; None: the preset's
    dtype: str = "float32"

    def sim(self, lanes: int, density: float) -> SimConfig:
        changes: dict[str, Any] = {"lanes": int(lanes), "vehicles_density": float(density), "traffic": self.traffic}
        if self.duration is not None:
            changes["duration"] = float(self.duration)
        return self.preset.sim.replace(**changes)

    @property
    def planner_batch(self) -> int:
        return self.batch or self.preset.batch

    @property
    def planner_iterations(self) -> int:
        return self.iterations or self.preset.iterations

    def to_dict(self) -> dict[str, Any]:
        return {"preset": self.preset.to_dict(), "traffic": self.traffic, "batch": self.planner_batch,
                "iterations": self.planner_iterations, "duration": self.duration, "dtype": self.dtype}

    def fingerprint(self) -> str:
        text = json.dumps(self.to_dict(), sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:12]


def planner_config(settings: BenchSettings, lanes: int, density: float, *, history: bool = True) -> PlannerConfig:
    """The planners' configuration on a road of ``lanes`` lanes at ``density``: the projection
    sized for that road's vehicles and the settings' iterations, and the road's v_des.
    ``history=False`` is planner mode (only the final iterate's violation; driving), True
    keeps every iterate's (training sums them)."""
    sim = settings.sim(lanes, density)
    return PlannerConfig(projection=projection_for(sim, iterations=settings.planner_iterations, history=history),
                         selection=PlannerConfig().selection.replace(v_des=sim.v_des))
