"""What defines a driving run's results, and the planner configuration it gives each road.

``BenchSettings`` is shared by ``diffproj bench`` (episodes of any planner) and ``diffproj
collect`` (episodes of the CEM expert); it is stored in their output directories, and its
fingerprint guards a resumed run against mixing settings.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..config import PlannerConfig, SafetyConfig, SelectionConfig
from .config import Preset, SimConfig, projection_for, vehicle_dimensions


STEPS = ("safe", "published")

#: what ``--step published`` changes in the simulation settings: the published code's obstacle
#: slots (the nearest cars now), constant-velocity prediction, the ellipse without the longitudinal
#: padding and with a 0.3 m margin (a = 7.50 m, b = 3.25 m), no headway and no clearance preference
PUBLISHED_SIM = {"obstacle_ranking": "distance", "prediction": "constant-velocity", "longitudinal_margin": 0.0,
                 "collision_margin": 0.3, "headway": 0.0, "clearance": 0.0}


@dataclass(frozen=True)
class BenchSettings:
    """What defines a benchmark run's results (stored in ``run.json``).

    ``step``: ``safe`` (the default) is the planning step with the safety candidates, the safe
    selection rule and the road-wide samplers; ``published`` is the published code's step (its
    samplers, the meta-cost rule, no safety candidates, ``PUBLISHED_SIM``). ``sim_changes``:
    (field, value) pairs that override ``SimConfig`` fields after the step's. ``weights``: a
    weights file (.eqx, with its .json) every learned planner of the run loads instead of the
    shipped one; its checksum is part of the settings (``to_dict``), so a run directory never
    mixes networks. ``grid_share``: the learned planners' share of the batch taken from the
    road-wide grid (``planners.learned``; 0, the default, is left out of ``to_dict``, so runs
    made before the option existed keep their fingerprint). ``shift_std``: the learned
    planners' shared speed and lateral shifts (m/s, m; ``planners.learned``; (0, 0), the default,
    is left out of ``to_dict`` likewise)."""

    preset: Preset
    traffic: str = "protocol"
    batch: int | None = None  # None: the preset's
    iterations: int | None = None
    duration: float | None = None  # s; None: the preset's
    dtype: str = "float32"
    step: str = "safe"
    sim_changes: tuple = ()
    weights: str | None = None  # None: the shipped weights
    grid_share: float = 0.0  # of the batch, learned planners only
    shift_std: tuple = (0.0, 0.0)  # (m/s, m), learned planners only

    def __post_init__(self) -> None:
        from ..planners.learned import check_grid_share, check_shift_std

        try:
            object.__setattr__(self, "grid_share", check_grid_share(self.grid_share))
            object.__setattr__(self, "shift_std", check_shift_std(self.shift_std))
        except ValueError as exc:
            raise ValueError(f"BenchSettings.{exc}") from None
        if self.step not in STEPS:
            raise ValueError(f"BenchSettings.step: must be one of {STEPS}, got {self.step!r}")
        if self.weights is not None:
            object.__setattr__(self, "weights", str(Path(self.weights).with_suffix(".eqx")))
            try:
                digest = hashlib.sha256(Path(self.weights).read_bytes()).hexdigest()
            except OSError as exc:
                raise ValueError(f"--weights {self.weights}: cannot be read ({exc.strerror})") from None
            object.__setattr__(self, "_weights_sha256", digest)
        object.__setattr__(self, "sim_changes", tuple(tuple(kv) for kv in self.sim_changes))
        self.preset.sim.replace(**dict(self.sim_changes))  # unknown fields and bad values fail here

    def sim(self, lanes: int, density: float) -> SimConfig:
        changes: dict[str, Any] = {"lanes": int(lanes), "vehicles_density": float(density), "traffic": self.traffic}
        if self.duration is not None:
            changes["duration"] = float(self.duration)
        if self.step == "published":
            changes |= PUBLISHED_SIM
        changes |= dict(self.sim_changes)
        return self.preset.sim.replace(**changes)

    @property
    def sampler(self) -> str:
        """The grid of ``grid``, ``batch`` and ``cem``: ``road`` for the safe step, ``published``
        for the published one."""
        return "published" if self.step == "published" else "road"

    @property
    def planner_batch(self) -> int:
        return self.batch or self.preset.batch

    @property
    def planner_iterations(self) -> int:
        return self.iterations or self.preset.iterations

    def to_dict(self) -> dict[str, Any]:
        return {"preset": self.preset.to_dict(), "traffic": self.traffic, "batch": self.planner_batch,
                "iterations": self.planner_iterations, "duration": self.duration, "dtype": self.dtype,
                "step": self.step, "sim_changes": [list(kv) for kv in self.sim_changes]} | (
                    {} if self.weights is None else
                    {"weights": {"file": Path(self.weights).name, "sha256": self._weights_sha256}}) | (
                    {"grid_share": self.grid_share} if self.grid_share else {}) | (
                    {"shift_std": list(self.shift_std)} if any(self.shift_std) else {})

    def fingerprint(self) -> str:
        text = json.dumps(self.to_dict(), sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:12]


def planner_config(settings: BenchSettings, lanes: int, density: float, *, history: bool = True) -> PlannerConfig:
    """The planners' configuration on a road of ``lanes`` lanes at ``density``: the projection
    sized for that road's vehicles, the settings' iterations and the preset's
    ``projection_changes`` (its penalties), the road's v_des, the
    predicted-contact box of its vehicles, and the settings' step (``safe``: the safety
    candidates and the safe selection rule; ``published``: neither). ``history=False`` is
    planner mode (only the final iterate's violation; driving), True keeps every iterate's
    (training sums them)."""
    sim = settings.sim(lanes, density)
    length, width = vehicle_dimensions()
    safe = settings.step == "safe"
    selection = SelectionConfig(v_des=sim.v_des, rule="safe" if safe else "meta-cost",
                                contact_length=length, contact_width=width, headway=sim.headway,
                                clearance=sim.clearance)
    safety = SafetyConfig(candidates=safe, lane_width=lane_width(), bound_inset=0.5 * width + sim.lane_margin)
    projection = projection_for(sim, iterations=settings.planner_iterations, history=history,
                                **dict(settings.preset.projection_changes))
    return PlannerConfig(projection=projection, selection=selection, safety=safety)


def lane_width() -> float:
    """Width of highway-env's straight lanes in m, read from the installed package."""
    from highway_env.road.lane import StraightLane

    return float(StraightLane.DEFAULT_WIDTH)
