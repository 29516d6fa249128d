"""Simulation settings (one flat, typed dataclass with units) and the named presets.

``SimConfig`` describes the traffic and the clock; ``Preset`` adds the planner sizes that go
with it. ``cpu`` is sized for a 2-core machine; ``paper`` is the paper's full protocol
(50 s episodes, 100 Hz simulation, 25 Hz policy, 2 x 50 configurations, batch 1000), with
larger collision and acceleration penalties (``PAPER_PENALTIES``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from ..config import ProjectionConfig, ConfigMixin, unit_field, require_finite, require

TRAFFIC_KINDS = ("protocol", "upstream")
RANKINGS = ("approach", "distance")
PREDICTIONS = ("constant-velocity", "lane-following", "braking", "braking-lane")


@dataclass(frozen=True)
class SimConfig(ConfigMixin):
    """highway-env traffic, clock and safety margins (straight multi-lane highway)."""

    traffic: str = unit_field("protocol", "-", "'protocol': the paper's slow traffic (project env id); "
                                       "'upstream': plain highway-v0 traffic")
    lanes: int = unit_field(4, "-", "number of lanes (2 and 4 are the benchmarked ones)")
    vehicles_count: int = unit_field(30, "-", "other vehicles spawned ahead of the ego")
    vehicles_density: float = unit_field(1.0, "-", "highway-env spawn density (1.0-3.0: higher is closer)")
    duration: float = unit_field(15.0, "s", "episode time limit")
    simulation_frequency: int = unit_field(10, "Hz", "physics steps per second")
    policy_frequency: int = unit_field(5, "Hz", "planning steps per second (each action is held 1/f s)")
    speed_limit: float = unit_field(15.0, "m/s", "lane speed limit; others spawn at 0.7-0.8 of it "
                                         "(protocol traffic only)")
    ego_initial_speed: float = unit_field(8.0, "m/s", "ego speed at reset (protocol traffic only)")
    ego_spacing: float = unit_field(2.0, "-", "highway-env spacing factor in front of the ego")
    min_spawn_gap: float = unit_field(5.0, "m", "after reset, vehicles (the ego included) are moved forward until "
                                        "every same-lane bumper-to-bumper gap is at least this; 0 keeps "
                                        "highway-env's spawn, which overlaps cars at density 3 (protocol "
                                        "traffic only)")
    brake_when_safer: bool = unit_field(True, "-", "at a step whose start violates a constraint, brake straight "
                                           "instead of the plan when braking has the lower meta-cost")
    v_des: float = unit_field(20.0, "m/s", "desired speed given to every planner")
    collision_margin: float = unit_field(0.6, "m", "added to each half-size of the two-vehicle box "
                                            "before fitting the collision ellipse (chosen against 0.3 m by "
                                            "the paired margin study of docs/driving.md)")
    lane_margin: float = unit_field(0.0, "m", "extra distance kept from the road edges")
    off_road_tolerance: float = unit_field(0.1, "m", "a centre this far beyond the lane bounds is off-road")
    longitudinal_margin: float = unit_field(2.0, "m", "added to the length half-size only before fitting the "
                                            "collision ellipse (a longer gap to the cars ahead and behind, about "
                                            "one planning interval at 10 m/s; the ellipse's width, and so the "
                                            "neighbouring lanes, unchanged)")
    headway: float = unit_field(1.0, "s", "time headway the safe selection prefers among feasible plans "
                                "(SelectionConfig.headway; 0: off)")
    clearance: float = unit_field(1.5, "m", "clearance to every car over the first 2 s that the safe selection "
                                  "prefers among feasible plans keeping the headway (SelectionConfig.clearance; "
                                  "0: off)")
    obstacle_ranking: str = unit_field("approach", "-", "which cars fill the obstacle slots: 'approach' (least "
                                       "distance over the next ranking_horizon s) or 'distance' (distance now, "
                                       "the published code)")
    ranking_horizon: float = unit_field(4.0, "s", "look-ahead of the 'approach' ranking")
    prediction: str = unit_field("braking", "-", "how the planners predict the other cars: "
                                 "'constant-velocity', 'lane-following' (no lateral velocity), 'braking' (a "
                                 "braking car at its mean velocity over braking_horizon) or 'braking-lane' (both)")
    braking_threshold: float = unit_field(0.5, "m/s^2", "deceleration above which a car counts as braking")
    braking_horizon: float = unit_field(2.0, "s", "the 'braking' prediction matches the braking car's position "
                                        "this far ahead")

    def __post_init__(self) -> None:
        cls = type(self)
        require(self.traffic in TRAFFIC_KINDS, cls, "traffic",
                 f"must be one of {TRAFFIC_KINDS}, got {self.traffic!r}")
        require(self.obstacle_ranking in RANKINGS, cls, "obstacle_ranking",
                f"must be one of {RANKINGS}, got {self.obstacle_ranking!r}")
        require(self.prediction in PREDICTIONS, cls, "prediction",
                f"must be one of {PREDICTIONS}, got {self.prediction!r}")
        for name in ("ranking_horizon", "braking_horizon"):
            require_finite(cls, name, getattr(self, name))
            require(getattr(self, name) > 0, cls, name, f"must be > 0, got {getattr(self, name)!r}")
        for name, lo in (("lanes", 1), ("vehicles_count", 0), ("simulation_frequency", 1),
                         ("policy_frequency", 1)):
            value = getattr(self, name)
            require(isinstance(value, int) and not isinstance(value, bool) and value >= lo, cls, name,
                     f"must be an integer >= {lo}, got {value!r}")
        require(self.simulation_frequency % self.policy_frequency == 0, cls, "simulation_frequency",
                 f"must be a multiple of policy_frequency ({self.policy_frequency} Hz), "
                 f"got {self.simulation_frequency} Hz")
        for name in ("vehicles_density", "duration", "speed_limit", "ego_spacing"):
            require_finite(cls, name, getattr(self, name))
            require(getattr(self, name) > 0, cls, name, f"must be > 0, got {getattr(self, name)!r}")
        require(isinstance(self.brake_when_safer, bool), cls, "brake_when_safer",
                 f"must be true or false, got {self.brake_when_safer!r}")
        for name in ("ego_initial_speed", "v_des", "collision_margin", "lane_margin", "off_road_tolerance",
                     "min_spawn_gap", "longitudinal_margin", "braking_threshold", "headway", "clearance"):
            require_finite(cls, name, getattr(self, name))
            require(getattr(self, name) >= 0, cls, name, f"must be >= 0, got {getattr(self, name)!r}")

    @property
    def steps(self) -> int:
        """Planning steps in one episode."""
        return int(round(self.duration * self.policy_frequency))

    @property
    def dt(self) -> float:
        """Seconds between planning steps."""
        return 1.0 / self.policy_frequency


def collision_ellipse(length: float, width: float, margin: float, longitudinal: float = 0.0) -> tuple[float, float]:
    """Semi-axes (a, b) in m of the collision ellipse for two vehicles of ``length`` x ``width``.

    Two such boxes touch when their centres' offset lies in a box of half-sizes
    (length + margin, width + margin); the smallest-area axis-aligned ellipse containing
    that box scales both half-sizes by sqrt(2). For highway-env's 5 m x 2 m vehicles and a
    0.6 m margin this gives a = 7.92 m, b = 3.68 m: below the 4 m lane width, so a car at
    the next lane's centre does not block the ego's lane. ``longitudinal`` m is added to the
    length half-size only (``SimConfig.longitudinal_margin``, 2 m when driving: a = 10.75 m).
    """
    return math.sqrt(2.0) * (length + margin + longitudinal), math.sqrt(2.0) * (width + margin)


def vehicle_dimensions() -> tuple[float, float]:
    """(length, width) of highway-env's vehicles in m, read from the installed package."""
    from highway_env.vehicle.kinematics import Vehicle

    return float(Vehicle.LENGTH), float(Vehicle.WIDTH)


def projection_for(sim: SimConfig, base: ProjectionConfig = ProjectionConfig(), **changes) -> ProjectionConfig:
    """The projection config used when driving: ellipse from the simulator's vehicles;
    ``changes`` set other fields in the part that owns each (``ProjectionConfig.updated``)."""
    length, width = vehicle_dimensions()
    a, b = collision_ellipse(length, width, sim.collision_margin, sim.longitudinal_margin)
    return base.updated(ellipse_a=a, ellipse_b=b, **changes)


@dataclass(frozen=True)
class Preset(ConfigMixin):
    """A simulation config plus the sizes (and projection penalties) every planner uses with it."""

    name: str = unit_field("cpu", "-", "preset name")
    sim: SimConfig = field(default_factory=SimConfig)
    batch: int = unit_field(250, "-", "samples per planning step, for every planner")
    iterations: int = unit_field(50, "-", "projection iterations per planning step")
    mppi_iterations: int = unit_field(10, "-", "MPPI distribution updates per planning step")
    episodes: int = unit_field(10, "-", "default episodes per planner and density")
    projection_changes: tuple = unit_field((), "-", "(field, value) pairs the planning step sets in "
                                           "ProjectionConfig, each in that field's unit (the penalties: -)")

    def __post_init__(self) -> None:
        cls = type(self)
        for name in ("batch", "iterations", "mppi_iterations", "episodes"):
            value = getattr(self, name)
            require(isinstance(value, int) and not isinstance(value, bool) and value >= 1, cls, name,
                     f"must be an integer >= 1, got {value!r}")
        pairs = tuple(tuple(kv) for kv in self.projection_changes)
        object.__setattr__(self, "projection_changes", pairs)
        require(all(len(kv) == 2 for kv in pairs), cls, "projection_changes", "must hold (field, value) pairs")
        fields = [k for k, _ in pairs]
        require(not {"iterations", "history"} & set(fields) and len(set(fields)) == len(fields), cls,
                "projection_changes", f"names each field once, and neither iterations (Preset.iterations) nor "
                f"history (the caller's); got {fields}")
        try:
            ProjectionConfig().updated(**dict(pairs))
        except (ValueError, TypeError) as exc:
            require(False, cls, "projection_changes", str(exc))

    def to_dict(self) -> dict:
        """The fields; ``projection_changes`` only where the preset has some, so a preset's
        settings id (``BenchSettings.fingerprint``) names only what it changes."""
        out = super().to_dict()
        if not self.projection_changes:
            del out["projection_changes"]
        else:
            out["projection_changes"] = [list(kv) for kv in self.projection_changes]
        return out


#: the paper preset's penalties on the collision and acceleration residuals (ProjectionConfig's
#: default is 100 each, the published code's): at 100 iterations, the largest share of feasible
#: float32 answers on the built-in suite of the values tried (benchmarks/production_penalty.py,
#: docs/convergence.md). The cpu preset keeps the defaults, on which its stored driving tables
#: and the learned planners' results are built.
PAPER_PENALTIES = (("rho_obstacle", 500.0), ("rho_acceleration", 500.0))

PRESETS = {
    "cpu": Preset(name="cpu", sim=SimConfig(duration=15.0, simulation_frequency=10, policy_frequency=5),
                  batch=250, iterations=50, mppi_iterations=30, episodes=50),
    "paper": Preset(name="paper", sim=SimConfig(duration=50.0, simulation_frequency=100, policy_frequency=25),
                    batch=1000, iterations=100, mppi_iterations=30, episodes=50,
                    projection_changes=PAPER_PENALTIES),
}


def get_preset(name: str) -> Preset:
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; known presets are {sorted(PRESETS)}") from None
