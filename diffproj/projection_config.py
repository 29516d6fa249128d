"""The projection's configuration in three parts: the problem it solves (``ProblemConfig``),
how the ADMM iterates (``AdmmConfig``) and how a batch executes (``ExecutionConfig``),
composed by ``ProjectionConfig`` (re-exported by ``diffproj.config``).

The three parts' field names are distinct, so ``ProjectionConfig.updated`` and the flat form
of ``ProjectionConfig.from_dict`` (the form of stored files) route each name to its part.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Mapping

from .config_base import ConfigMixin, require, require_finite, unit_field


@dataclass(frozen=True)
class ProblemConfig(ConfigMixin):
    """The projection problem (paper eq. 9-11): obstacle slots, collision ellipse, limits."""

    max_obstacles: int = unit_field(10, "-", "obstacle slots K (unused slots are masked)")
    ellipse_a: float = unit_field(6.0, "m", "longitudinal semi-axis of the collision ellipse")
    ellipse_b: float = unit_field(3.2, "m", "lateral semi-axis of the collision ellipse")
    v_min: float = unit_field(0.0, "m/s", "lower speed bound (>0 makes a standing start infeasible)")
    v_max: float = unit_field(30.0, "m/s", "upper speed bound")
    a_max: float = unit_field(8.0, "m/s^2", "acceleration norm bound")

    def __post_init__(self) -> None:
        cls = type(self)
        require(isinstance(self.max_obstacles, int) and 0 <= self.max_obstacles <= 64, cls,
                 "max_obstacles", f"must be an integer in [0, 64], got {self.max_obstacles!r}")
        for name in ("ellipse_a", "ellipse_b", "v_max", "a_max"):
            value = getattr(self, name)
            require_finite(cls, name, value)
            require(value > 0, cls, name, f"must be > 0, got {value!r}")
        require_finite(cls, "v_min", self.v_min)
        require(0 <= self.v_min < self.v_max, cls, "v_min",
                 f"must satisfy 0 <= v_min < v_max ({self.v_max}), got {self.v_min!r}")


@dataclass(frozen=True)
class AdmmConfig(ConfigMixin):
    """How the ADMM iterates (paper appendix): the penalties, their growth, the iterations."""

    rho_anchor: float = unit_field(1.0, "-", "weight of 1/2 ||xi - xi*||^2")
    rho_obstacle: float = unit_field(100.0, "-", "penalty on the collision residual")
    rho_velocity: float = unit_field(100.0, "-", "penalty on the velocity residual")
    rho_acceleration: float = unit_field(100.0, "-", "penalty on the acceleration residual")
    rho_lane: float = unit_field(100.0, "-", "penalty on the lane-bound residual")
    rho_growth: tuple = unit_field((0.01, 100.0), "-", "(start, end) factor on all four penalties: grows "
                           "geometrically from start to end over the run's iterations, then stays; "
                           "equal values keep rho fixed")
    iterations: int = unit_field(100, "-", "fixed-point iterations (unrolled with lax.scan)")

    def __post_init__(self) -> None:
        cls = type(self)
        for name in ("rho_anchor", "rho_obstacle", "rho_velocity", "rho_acceleration", "rho_lane"):
            value = getattr(self, name)
            require_finite(cls, name, value)
            require(value > 0, cls, name, f"must be > 0, got {value!r}")
        if isinstance(self.rho_growth, list):
            object.__setattr__(self, "rho_growth", tuple(self.rho_growth))
        require(isinstance(self.rho_growth, tuple) and len(self.rho_growth) == 2 and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0
            for v in self.rho_growth), cls, "rho_growth",
            f"must be a pair (start, end) of positive numbers, got {self.rho_growth!r}")
        require(isinstance(self.iterations, int) and not isinstance(self.iterations, bool)
                 and self.iterations >= 0, cls, "iterations",
                 f"must be an integer >= 0, got {self.iterations!r}")

    def scaled(self, factor: float) -> "AdmmConfig":
        """The same iteration with all four constraint penalties multiplied by ``factor``."""
        require_finite(type(self), "factor", factor)
        require(factor > 0, type(self), "factor", f"must be > 0, got {factor!r}")
        return self.replace(rho_obstacle=self.rho_obstacle * factor, rho_velocity=self.rho_velocity * factor,
                            rho_acceleration=self.rho_acceleration * factor, rho_lane=self.rho_lane * factor)


@dataclass(frozen=True)
class ExecutionConfig(ConfigMixin):
    """How a projection executes: what it records, its memory in reverse mode, its batch split.
    None changes the problem. ``history`` and ``checkpoint`` left the answers' bits as they
    were on the built-in scenes; ``chunk_size`` and ``shard_batch`` compile for smaller
    batches, which changes float32 rounding, and many iterations can amplify that on some
    samples (benchmarks/README.md)."""

    history: bool = unit_field(True, "-", "record the violation of every iterate (False: of the final "
                       "iterate only, which saves a full constraint pass per iteration: planner mode)")
    checkpoint: bool = unit_field(False, "-", "rematerialise each iteration in reverse mode (memory)")
    chunk_size: int = unit_field(0, "-", "project_batch works through larger batches this many at a time "
                                 "(0 = all at once)")
    shard_batch: bool = unit_field(True, "-", "project_batch splits a batch across the host CPU devices "
                                   "(one per core, diffproj/_xla.py); the same answers up to rounding, "
                                   "fewer thread joins")

    def __post_init__(self) -> None:
        cls = type(self)
        for name in ("history", "checkpoint", "shard_batch"):
            require(isinstance(getattr(self, name), bool), cls, name, f"must be a bool, got {getattr(self, name)!r}")
        require(isinstance(self.chunk_size, int) and not isinstance(self.chunk_size, bool)
                 and self.chunk_size >= 0, cls, "chunk_size",
                 f"must be an integer >= 0, got {self.chunk_size!r}")


PARTS: dict[str, type] = {"problem": ProblemConfig, "admm": AdmmConfig, "execution": ExecutionConfig}


def part_of_field() -> dict[str, str]:
    """{field name: the part ("problem", "admm", "execution") that owns it}."""
    return {f.name: part for part, kind in PARTS.items() for f in dataclasses.fields(kind)}


@dataclass(frozen=True)
class ProjectionConfig(ConfigMixin):
    """The projection optimizer (paper eq. 9-11 and appendix): its problem, its ADMM
    hyperparameters and its execution; each part is validated on its own."""

    problem: ProblemConfig = field(default_factory=ProblemConfig)
    admm: AdmmConfig = field(default_factory=AdmmConfig)
    execution: ExecutionConfig = field(default_factory=ExecutionConfig)

    def __post_init__(self) -> None:
        for name, kind in PARTS.items():
            require(isinstance(getattr(self, name), kind), type(self), name,
                    f"must be a {kind.__name__}, got {type(getattr(self, name)).__name__}")

    def updated(self, **fields: Any) -> "ProjectionConfig":
        """A copy with each named field replaced in the part that owns it (tests, benchmarks)."""
        owners = part_of_field()
        unknown = sorted(set(fields) - set(owners))
        if unknown:
            raise ValueError(f"ProjectionConfig: unknown field(s) {unknown}; known fields are {sorted(owners)}")
        changes = {}
        for part in PARTS:
            mine = {k: v for k, v in fields.items() if owners[k] == part}
            if mine:
                changes[part] = getattr(self, part).replace(**mine)
        return dataclasses.replace(self, **changes)

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> "ProjectionConfig":
        """From the nested form {"problem": {...}, "admm": {...}, "execution": {...}} (``to_dict``)
        or the flat form {"iterations": 50, "v_max": 30, ...} (stored files); not a mix."""
        require(isinstance(values, Mapping), cls, "from_dict", f"needs a mapping, got {type(values).__name__}")
        nested = sorted(set(values) & set(PARTS))
        flat = sorted(set(values) - set(PARTS))
        if nested and flat:
            raise ValueError(f"ProjectionConfig: mixes the nested form {nested} with flat field(s) {flat}; "
                             f"use one form (nested keys: {sorted(PARTS)})")
        if flat:
            return cls().updated(**values)
        for name in nested:
            require(isinstance(values[name], Mapping), cls, name,
                    f"must be a mapping of {PARTS[name].__name__} fields, got {values[name]!r}")
        return cls(**{name: PARTS[name].from_dict(values[name]) for name in nested})

    def replace(self, **changes: Any) -> "ProjectionConfig":
        """A copy with whole parts replaced; ``updated`` replaces single fields."""
        flat = sorted(set(changes) & set(part_of_field()))
        if flat:
            raise ValueError(f"ProjectionConfig.replace: takes the parts {sorted(PARTS)}, not field(s) {flat}; "
                             "use ProjectionConfig.updated for those")
        return super().replace(**changes)

    @classmethod
    def units(cls) -> dict[str, str]:
        """Units of every part's fields, by field name."""
        return {k: v for kind in PARTS.values() for k, v in kind.units().items()}

    def scaled(self, factor: float) -> "ProjectionConfig":
        """The same problem with all four constraint penalties multiplied by ``factor``."""
        return self.replace(admm=self.admm.scaled(factor))
