"""Typed, validated configuration for the basis, the behavioural QP, the projection (its three
parts, ``diffproj/projection_config.py``, re-exported here) and the planning step.

Every field carries its unit in ``metadata["unit"]``. Configs are frozen (hashable), so a
solver built from one can be passed through ``jax.jit`` as a static value, and they are
checked when constructed: a bad value raises ``ValueError`` naming the field.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping

from .config_base import ConfigMixin, require, require_finite, unit_field
from .projection_config import AdmmConfig, ExecutionConfig, ProblemConfig, ProjectionConfig

__all__ = ["ConfigMixin", "require", "require_finite", "unit_field", "BasisConfig", "BehaviourConfig",
           "ProblemConfig", "AdmmConfig", "ExecutionConfig", "ProjectionConfig", "SelectionConfig",
           "SafetyConfig", "RestartConfig", "VehicleConfig", "PlannerConfig", "SELECTION_RULES"]


@dataclass(frozen=True)
class BasisConfig(ConfigMixin):
    """Bernstein trajectory basis sampled on ``linspace(0, horizon, num_samples)``."""

    degree: int = unit_field(10, "-", "polynomial degree n (n + 1 coefficients per axis)")
    horizon: float = unit_field(15.0, "s", "planning horizon t_fin")
    num_samples: int = unit_field(100, "-", "time samples on which constraints are enforced")

    def __post_init__(self) -> None:
        cls = type(self)
        require(isinstance(self.degree, int) and 3 <= self.degree <= 30, cls, "degree",
                 f"must be an integer in [3, 30], got {self.degree!r}")
        require_finite(cls, "horizon", self.horizon)
        require(self.horizon > 0, cls, "horizon", f"must be > 0 s, got {self.horizon!r}")
        require(isinstance(self.num_samples, int) and self.num_samples >= 8, cls,
                 "num_samples", f"must be an integer >= 8, got {self.num_samples!r}")

    @property
    def num_coefficients(self) -> int:
        return self.degree + 1


@dataclass(frozen=True)
class BehaviourConfig(ConfigMixin):
    """Behavioural QP (paper eq. 3-4): set-point tracking per horizon segment."""

    num_segments: int = unit_field(4, "-", "horizon segments, one (speed, offset) pair each")
    speed_gain: float = unit_field(20.0, "1/s", "kappa of the speed tracking term (P only)")
    lateral_position_gain: float = unit_field(20.0, "1/s^2", "kappa_p of the lateral PD term")
    lateral_velocity_gain: float = unit_field(2.0 * math.sqrt(20.0), "1/s", "kappa_v of the lateral PD term")
    smoothness_weight: float = unit_field(1.0, "-", "weight of sum of squared accelerations")
    terminal_lateral_velocity: bool = unit_field(True, "-", "enforce yd(t_fin) = 0")

    def __post_init__(self) -> None:
        cls = type(self)
        require(isinstance(self.num_segments, int) and self.num_segments >= 1, cls,
                 "num_segments", f"must be an integer >= 1, got {self.num_segments!r}")
        for name in ("speed_gain", "lateral_position_gain", "lateral_velocity_gain",
                     "smoothness_weight"):
            value = getattr(self, name)
            require_finite(cls, name, value)
            require(value >= 0, cls, name, f"must be >= 0, got {value!r}")
        require(self.smoothness_weight > 0 or self.speed_gain > 0, cls, "smoothness_weight",
                 "smoothness_weight and speed_gain cannot both be 0 (the QP would be singular)")

    @property
    def num_inputs(self) -> int:
        """Length of a behavioural input p: speeds then offsets, one per segment."""
        return 2 * self.num_segments


SELECTION_RULES = ("safe", "meta-cost")


@dataclass(frozen=True)
class SelectionConfig(ConfigMixin):
    """How one sample is chosen among the projected ones (``diffproj.selection``).

    ``safe``: if any sample is feasible (c_res <= ``feasible_residual``), the feasible sample of
    lowest meta-cost, among those that keep ``headway`` to the cars ahead when any does (and
    among those, the ones that keep ``clearance`` to every car, when any does); otherwise the
    sample whose first predicted contact with a car (the two
    bodies' boxes, grown by ``contact_margin``) comes latest, ties broken by the lower c_res.
    Speed never offsets a violation. ``meta-cost``: the published rule, the lowest meta-cost
    among the ``top_k`` lowest residuals and the feasible samples."""

    rule: str = unit_field("safe", "-", "'safe' (feasible first, then the latest predicted contact) or "
                           "'meta-cost' (the published rule)")
    top_k: int = unit_field(10, "-", "meta-cost rule: keep this many lowest-residual samples")
    speed_weight: float = unit_field(0.001, "s/m", "weight of ||xd - v_des|| in the meta-cost")
    v_des: float = unit_field(20.0, "m/s", "default desired speed when a scene gives none")
    feasible_residual: float = unit_field(0.01, "m", "a sample with c_res at most this is feasible (it "
                                              "competes on the meta-cost; 0 keeps only the top-k)")
    contact_length: float = unit_field(5.0, "m", "vehicle length for the predicted-contact test (ego and cars)")
    contact_width: float = unit_field(2.0, "m", "vehicle width for the predicted-contact test")
    contact_margin: float = unit_field(0.25, "m", "added to each half-size of the two-vehicle box in the "
                                       "predicted-contact test")
    contact_horizon: float = unit_field(4.0, "s", "safe rule: predicted contacts from this time on count as none "
                                        "(the residual decides between such plans)")
    headway: float = unit_field(0.0, "s", "safe rule: among the feasible samples, those whose bumper gap to every "
                                "predicted car ahead in their path stays at least this times their speed "
                                "(over headway_horizon) are preferred; 0: off")
    headway_horizon: float = unit_field(3.0, "s", "how far ahead the headway is checked")
    clearance: float = unit_field(0.0, "m", "safe rule: among the feasible samples that keep the headway, "
                                  "those whose bodies stay at least this far from every predicted car over "
                                  "the first 2 s are preferred; 0: off")

    def __post_init__(self) -> None:
        cls = type(self)
        require(self.rule in SELECTION_RULES, cls, "rule", f"must be one of {SELECTION_RULES}, got {self.rule!r}")
        require(isinstance(self.top_k, int) and self.top_k >= 1, cls, "top_k",
                 f"must be an integer >= 1, got {self.top_k!r}")
        for name in ("speed_weight", "v_des", "feasible_residual", "contact_margin", "headway", "clearance"):
            require_finite(cls, name, getattr(self, name))
            require(getattr(self, name) >= 0, cls, name, f"must be >= 0, got {getattr(self, name)!r}")
        for name in ("contact_length", "contact_width", "headway_horizon", "contact_horizon"):
            require_finite(cls, name, getattr(self, name))
            require(getattr(self, name) > 0, cls, name, f"must be > 0, got {getattr(self, name)!r}")


@dataclass(frozen=True)
class SafetyConfig(ConfigMixin):
    """Safety candidates: behavioural inputs put into every batch of a planning step, whatever
    the sampler (``diffproj.safety``): keep the current lane and follow the car ahead at its
    speed, follow it ``slower`` m/s slower, and stop in the lane."""

    candidates: bool = unit_field(True, "-", "put the safety candidates into every batch")
    lane_width: float = unit_field(4.0, "m", "width of a lane (the lane centres are found from the lane bounds)")
    bound_inset: float = unit_field(1.0, "m", "distance from the road edge to the lane bound of the ego centre "
                                    "(half the ego width plus the lane margin)")
    follow_range: float = unit_field(100.0, "m", "a car ahead within this distance in the ego's lane is followed")
    slower: float = unit_field(3.0, "m/s", "the second candidate follows the car ahead this much slower")

    def __post_init__(self) -> None:
        cls = type(self)
        require(isinstance(self.candidates, bool), cls, "candidates", f"must be a bool, got {self.candidates!r}")
        for name in ("lane_width", "follow_range", "slower"):
            require_finite(cls, name, getattr(self, name))
            require(getattr(self, name) > 0, cls, name, f"must be > 0, got {getattr(self, name)!r}")
        require_finite(cls, "bound_inset", self.bound_inset)
        require(0 <= self.bound_inset < self.lane_width, cls, "bound_inset",
                f"must be in [0, lane_width), got {self.bound_inset!r}")

    #: rows a batch gives up to the candidates (follow, follow slower, stop)
    count = 3


@dataclass(frozen=True)
class RestartConfig(ConfigMixin):
    """Batch restarts in a planning step: part-way through the projection, samples that are
    still far from feasible continue from the state (iterate, duals, penalty) of a feasible sample
    of the same batch, the one whose anchor is nearest, and then descend towards their own
    anchor. The feasible set is the same for every sample of a scene, so this moves a sample
    out of an infeasible basin that no local method leaves (docs/convergence.md)."""

    at: float = unit_field(0.5, "-", "fraction of the projection iterations after which samples restart "
                           "(0 = off: every sample on its own)")
    residual: float = unit_field(0.01, "m", "c_res at or below which a sample can be a donor")
    above: float = unit_field(0.3, "m", "c_res above which a sample is restarted (below, it is taken to be "
                              "converging on its own: on four-lane-dense, every sample that ends feasible "
                              "alone was at <= 0.26 m by 65 % of the run)")
    donors: int = unit_field(64, "-", "the lowest-residual samples considered as donors")

    def __post_init__(self) -> None:
        cls = type(self)
        require_finite(cls, "at", self.at)
        require(0.0 <= self.at < 1.0, cls, "at", f"must be in [0, 1), got {self.at!r}")
        require_finite(cls, "residual", self.residual)
        require(self.residual >= 0, cls, "residual", f"must be >= 0, got {self.residual!r}")
        require_finite(cls, "above", self.above)
        require(self.above >= self.residual, cls, "above",
                f"must be >= residual ({self.residual}), got {self.above!r}")
        require(isinstance(self.donors, int) and not isinstance(self.donors, bool) and self.donors >= 1, cls,
                "donors", f"must be an integer >= 1, got {self.donors!r}")


@dataclass(frozen=True)
class VehicleConfig(ConfigMixin):
    """Ego vehicle limits of the driving stack's controller (diffproj/sim/control.py)."""

    steer_max: float = unit_field(0.6, "rad", "steering angle limit of the commands sent to highway-env")

    def __post_init__(self) -> None:
        cls = type(self)
        require_finite(cls, "steer_max", self.steer_max)
        require(self.steer_max > 0, cls, "steer_max", f"must be > 0, got {self.steer_max!r}")


@dataclass(frozen=True)
class PlannerConfig(ConfigMixin):
    """Everything one planning step needs; nested configs are validated on their own."""

    basis: BasisConfig = field(default_factory=BasisConfig)
    behaviour: BehaviourConfig = field(default_factory=BehaviourConfig)
    projection: ProjectionConfig = field(default_factory=ProjectionConfig)
    selection: SelectionConfig = field(default_factory=SelectionConfig)
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    restart: RestartConfig = field(default_factory=RestartConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)

    def __post_init__(self) -> None:
        for name, kind in (("basis", BasisConfig), ("behaviour", BehaviourConfig),
                           ("projection", ProjectionConfig), ("selection", SelectionConfig),
                           ("vehicle", VehicleConfig), ("restart", RestartConfig), ("safety", SafetyConfig)):
            require(isinstance(getattr(self, name), kind), type(self), name,
                     f"must be a {kind.__name__}, got {type(getattr(self, name)).__name__}")
        require(self.basis.num_samples >= self.behaviour.num_segments, type(self), "behaviour",
                 "num_segments cannot exceed basis.num_samples")

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> "PlannerConfig":
        parts = {"basis": BasisConfig, "behaviour": BehaviourConfig,
                 "projection": ProjectionConfig, "selection": SelectionConfig,
                 "vehicle": VehicleConfig, "restart": RestartConfig, "safety": SafetyConfig}
        unknown = sorted(set(values) - set(parts))
        if unknown:
            raise ValueError(f"PlannerConfig: unknown config key(s) {unknown}; "
                             f"known keys are {sorted(parts)}")
        return cls(**{k: parts[k].from_dict(v) for k, v in values.items()})
