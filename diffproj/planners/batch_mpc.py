"""Batch-MPC (Adajania et al. 2022): sample goal states, reach them exactly, then project.

Each sample is a goal (terminal speed v_f, terminal lateral position y_f) on a grid: speeds in
v_des +- 12 m/s, positions across the lane bounds (25 x 40 = 1000 in the published code; the
``road`` sampler spans 0 to v_max with 1.3 speeds per position, 18 x 13 at a batch of 250). Its
anchor solves the behavioural tracking cost towards the goal with terminal equalities
xd(T) = v_f, xdd(T) = 0, y(T) = y_f, yd(T) = 0, ydd(T) = 0 on top of the initial conditions.
The projection keeps the initial conditions; by default the previous step's plan is carried
over as one of the samples (its own initialisation, see ``ProjectionPlanner``).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from .._linalg import equality_qp_maps
from ..basis import make_basis
from ..behaviour import GRID_SAMPLERS
from ..config import BasisConfig, BehaviourConfig, PlannerConfig, ProjectionConfig, ConfigMixin, unit_field
from ..qp import axis_cost, segment_matrix
from ..scene import Scene
from .base import ProjectionPlanner, Proposal, StepContext


@functools.lru_cache(maxsize=8)
def goal_qp_maps(basis_config: BasisConfig, behaviour_config: BehaviourConfig):
    """Per axis (goal column (n,), map from the equality right-hand side (n, me))."""
    basis = make_basis(basis_config)
    S = segment_matrix(basis.num_samples, behaviour_config.num_segments)
    maps = []
    for axis in ("x", "y"):
        Q, L = axis_cost(basis, S, behaviour_config, axis)
        if axis == "x":  # x(0), xd(0), xdd(0), xd(T), xdd(T)
            A = np.stack([basis.W[0], basis.Wd[0], basis.Wdd[0], basis.Wd[-1], basis.Wdd[-1]])
        else:  # y(0), yd(0), ydd(0), yd(T), y(T), ydd(T)
            A = np.stack([basis.W[0], basis.Wd[0], basis.Wdd[0], basis.Wd[-1], basis.W[-1], basis.Wdd[-1]])
        goal = (-L @ np.ones(S.shape[1]))[:, None]  # the same set point in every segment
        C_goal, C_b, _, _ = equality_qp_maps(Q, A, goal)
        maps.append((C_goal[:, 0], C_b))
    return maps


def goal_anchors(speeds, positions, ego, basis_config: BasisConfig = BasisConfig(),
                 behaviour_config: BehaviourConfig = BehaviourConfig()) -> np.ndarray:
    """(B, 2n) anchors reaching terminal speed ``speeds`` (B,) and lateral ``positions`` (B,)."""
    speeds = np.asarray(speeds, dtype=np.float64)
    positions = np.asarray(positions, dtype=np.float64)
    vx, vy, ax, ay = (float(v) for v in np.asarray(ego, dtype=np.float64))
    (gx, Bx), (gy, By) = goal_qp_maps(basis_config, behaviour_config)
    zeros = np.zeros_like(speeds)
    bx = np.stack([zeros, zeros + vx, zeros + ax, speeds, zeros], axis=1)
    by = np.stack([zeros, zeros + vy, zeros + ay, zeros, positions, zeros], axis=1)
    cx = speeds[:, None] * gx[None, :] + bx @ Bx.T
    cy = positions[:, None] * gy[None, :] + by @ By.T
    return np.concatenate([cx, cy], axis=1)


#: terminal speeds per terminal lateral position of the published goal grid (25 x 40 = 1000)
PUBLISHED_SPEEDS_PER_POSITION = 25.0 / 40.0


def goal_split(batch: int, speeds_per_position: float = PUBLISHED_SPEEDS_PER_POSITION) -> tuple[int, int]:
    """(terminal speeds, terminal lateral positions) of a goal grid of at most ``batch`` goals
    with about ``speeds_per_position`` speeds per position: 12 x 20 at 250 for the published
    25 : 40, 18 x 13 at 250 for the road sampler's 1.3."""
    n_speed = max(1, min(batch, int(round(math.sqrt(batch * float(speeds_per_position))))))
    return n_speed, max(1, batch // n_speed)


def goal_grid(v_des: float, lower: float, upper: float, batch: int, *, speed_span: float = 12.0,
              projection: ProjectionConfig = ProjectionConfig(), sampler: str = "published",
              speeds_per_position: float = PUBLISHED_SPEEDS_PER_POSITION) -> tuple[np.ndarray, np.ndarray]:
    """Terminal (speeds, positions), each (B,), B <= batch, split by ``goal_split``.
    Speeds span v_des +- speed_span (``published``) or 0 to v_max (``road``)."""
    if sampler not in GRID_SAMPLERS:
        raise ValueError(f"unknown goal sampler {sampler!r}; known samplers are {list(GRID_SAMPLERS)}")
    n_speed, n_pos = goal_split(batch, speeds_per_position)
    low, high = (v_des - speed_span, v_des + speed_span) if sampler == "published" else (0.0, projection.problem.v_max)
    speeds = np.clip(np.linspace(low, high, n_speed), 0.0, projection.problem.v_max)
    positions = np.linspace(lower, upper, n_pos) if n_pos > 1 else np.array([0.5 * (lower + upper)])
    sv, pv = np.meshgrid(speeds, positions, indexing="ij")
    return sv.ravel(), pv.ravel()


@dataclass(frozen=True)
class BatchMPCConfig(ConfigMixin):
    sampler: str = unit_field("road", "-", "'road': terminal speeds 0 to v_max; 'published': v_des +- speed_span")
    speed_span: float = unit_field(12.0, "m/s", "the published terminal speeds span v_des +- this")
    warm_start: bool = unit_field(True, "-", "replace one sample by the shifted previous plan")
    speeds_per_position: float = unit_field(1.3, "-", "terminal speeds per terminal lateral position "
                                            "of the 'road' goal grid (18 x 13 at 250); 'published' keeps 25 : 40")


class BatchMPCPlanner(ProjectionPlanner):
    name = "batch"

    def __init__(self, config: PlannerConfig, batch: int, *, dtype: str = "float32",
                 batch_mpc: BatchMPCConfig = BatchMPCConfig()) -> None:
        super().__init__(config, batch, dtype=dtype, warm_start=batch_mpc.warm_start)
        self.batch_mpc = batch_mpc
        self.speed_span = batch_mpc.speed_span

    def anchors(self, scene: Scene, context: StepContext) -> Proposal:
        lower, upper = (float(v) for v in np.asarray(scene.lanes))
        speeds, positions = goal_grid(float(np.asarray(scene.v_des)), lower, upper, self.batch,
                                      speed_span=self.speed_span, projection=self.config.projection,
                                      sampler=self.batch_mpc.sampler, speeds_per_position=self._split_ratio)
        return Proposal(goal_anchors(speeds, positions, scene.ego, self.config.basis, self.config.behaviour))

    @property
    def _split_ratio(self) -> float:
        return self.batch_mpc.speeds_per_position if self.batch_mpc.sampler == "road" else PUBLISHED_SPEEDS_PER_POSITION

    def describe(self) -> dict[str, Any]:
        return super().describe() | {"sampler": self.batch_mpc.sampler, "speed_span_mps": self.speed_span,
                                     "goal_grid": list(goal_split(self.batch, self._split_ratio))}
