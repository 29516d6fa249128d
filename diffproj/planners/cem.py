"""Cross-entropy-method expert: the offline planner that demonstrates for the CVAE.

Round 0 projects the MPC-Grid samples; every later round samples behavioural inputs from a
Gaussian refitted (mean and diagonal std) to the ``elites`` best samples of the previous round
(feasible ones first, then by meta-cost), and projects them. Every round is a planning step
(``Planner.plan_step``: the safety candidates in place, the selection rule of the config), and
the answer is the choice, by that same rule, among the rounds' choices. Sampling is seeded by
the episode seed and the step index.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..behaviour import clip_behaviour, grid_inputs
from ..config import PlannerConfig, ConfigMixin, unit_field
from ..planner import Planner
from ..safety import safety_behaviours, safety_rows
from ..scene import Scene, validate_scene
from ..selection import meta_cost, select
from .base import MotionPlanner, PlanOutput, StepContext


@dataclass(frozen=True)
class CEMConfig(ConfigMixin):
    rounds: int = unit_field(3, "-", "sampling rounds (round 0 is the grid)")
    elites: int = unit_field(25, "-", "samples the distribution is refitted to")
    min_std_speed: float = unit_field(0.5, "m/s", "floor on the speed std")
    min_std_offset: float = unit_field(0.2, "m", "floor on the offset std")


@eqx.filter_jit
def _round(planner: Planner, scene: Scene, p, safety):
    out = planner.plan_step(scene, p, safety=safety)
    total = out.history.total[..., -1]
    cost = meta_cost(out.xi, total, scene.v_des, planner.config.selection, planner.config.basis)
    return out.xi, out.lam, total, cost, out.selection.index


@eqx.filter_jit
def _choose(planner: Planner, scene: Scene, xi, total):
    """The index among the rounds' choices xi (R, 2n), by the planning step's own rule."""
    return select(xi, total, scene.v_des, planner.config.selection, planner.config.basis, scene).index


class CEMPlanner(MotionPlanner):
    name = "cem"

    def __init__(self, config: PlannerConfig, batch: int, *, dtype: str = "float32",
                 cem: CEMConfig = CEMConfig(), sampler: str = "road") -> None:
        super().__init__(config, batch, dtype=dtype)
        self.cem = cem
        self.sampler = sampler
        self.planner = Planner(config)

    def plan(self, scene: Scene, context: StepContext) -> PlanOutput:
        validate_scene(scene, name=self.name, max_obstacles=self.config.projection.problem.max_obstacles)
        m = self.config.behaviour.num_segments
        v_max = self.config.projection.problem.v_max
        tol = self.config.selection.feasible_residual
        p = clip_behaviour(grid_inputs(scene, self.batch, self.sampler, v_max, config=self.config.behaviour),
                           scene.lanes, v_max, m)
        rng = np.random.default_rng([self.seed, context.step])
        scene_d = Scene(*(np.asarray(a, self.dtype) for a in scene))
        safety = None
        if self.config.safety.candidates and safety_rows(self.batch):
            safety = safety_behaviours(scene, self.config.safety, self.config.behaviour)
        chosen = []  # per round: (xi, p, lam, residual) of its choice
        mean, std = p.mean(axis=0), p.std(axis=0)
        for r in range(self.cem.rounds):
            if r > 0:
                p = clip_behaviour(mean + std * rng.standard_normal((p.shape[0], p.shape[1])), scene.lanes, v_max, m)
            if safety is not None:  # the rows the step gives the safety candidates (Planner.place_rows)
                rows = safety_rows(p.shape[0], safety.shape[0])
                p[rows.start:rows.stop] = clip_behaviour(safety, scene.lanes, v_max, m)
            xi, lam, total, cost, index = jax.device_get(_round(
                self.planner, scene_d, jnp.asarray(p, self.dtype), None if safety is None else jnp.asarray(safety, self.dtype)))
            cost = np.where(np.isfinite(cost), cost, np.inf)
            index = int(index)
            chosen.append((np.asarray(xi[index], np.float64), p[index].copy(), np.asarray(lam[index], np.float64),
                           float(total[index])))
            # elites: feasible samples first, then by meta-cost
            order = np.lexsort((cost, ~(np.asarray(total) <= tol)))
            elite = p[order[: self.cem.elites]]
            mean = elite.mean(axis=0)
            std = elite.std(axis=0)
            std[:m] = np.maximum(std[:m], self.cem.min_std_speed)
            std[m:] = np.maximum(std[m:], self.cem.min_std_offset)
        best = int(_choose(self.planner, scene_d, jnp.asarray(np.stack([c[0] for c in chosen]), self.dtype),
                           jnp.asarray([c[3] for c in chosen], self.dtype)))
        xi, p_best, lam, residual = chosen[best]
        if not np.all(np.isfinite(xi)):
            raise FloatingPointError("cem: the projection produced non-finite values")
        return PlanOutput(xi=xi, candidates=None, residual=residual,
                          info={"behaviour": p_best, "multipliers": lam, "round": best})

    def describe(self) -> dict[str, Any]:
        return super().describe() | {"cem": self.cem.to_dict(), "sampler": self.sampler}
