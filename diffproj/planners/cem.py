"""Cross-entropy-method expert: the offline planner that demonstrates for the CVAE.

Round 0 projects the MPC-Grid samples; every later round samples behavioural inputs from a
Gaussian refitted (mean and diagonal std) to the ``elites`` lowest meta-cost samples of the
previous round, and projects them. The answer is the lowest meta-cost sample of all rounds.
Every round uses the shared projection (``Planner.plan_step``); sampling is seeded by the
episode seed and the step index.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..behaviour import clip_behaviour, default_grid
from ..config import PlannerConfig, ConfigMixin, unit_field
from ..planner import Planner
from ..scene import Scene, validate_scene
from ..selection import meta_cost
from .base import MotionPlanner, PlanOutput, StepContext


@dataclass(frozen=True)
class CEMConfig(ConfigMixin):
    rounds: int = unit_field(3, "-", "sampling rounds (round 0 is the grid)")
    elites: int = unit_field(25, "-", "samples the distribution is refitted to")
    min_std_speed: float = unit_field(0.5, "m/s", "floor on the speed std")
    min_std_offset: float = unit_field(0.2, "m", "floor on the offset std")


@eqx.filter_jit
def _round(planner: Planner, scene: Scene, p):
    out = planner.plan_step(scene, p)
    total = out.history.total[..., -1]
    cost = meta_cost(out.xi, total, scene.v_des, planner.config.selection, planner.config.basis)
    return out.xi, out.lam, total, cost


class CEMPlanner(MotionPlanner):
    name = "cem"

    def __init__(self, config: PlannerConfig, batch: int, *, dtype: str = "float32",
                 cem: CEMConfig = CEMConfig()) -> None:
        super().__init__(config, batch, dtype=dtype)
        self.cem = cem
        self.planner = Planner(config)

    def plan(self, scene: Scene, context: StepContext) -> PlanOutput:
        validate_scene(scene, name=self.name, max_obstacles=self.config.projection.max_obstacles)
        m = self.config.behaviour.num_segments
        v_max = self.config.projection.v_max
        p = clip_behaviour(default_grid(scene, self.batch, config=self.config.behaviour), scene.lanes, v_max, m)
        rng = np.random.default_rng([self.seed, context.step])
        scene_d = Scene(*(np.asarray(a, self.dtype) for a in scene))
        best = None
        mean, std = p.mean(axis=0), p.std(axis=0)
        for r in range(self.cem.rounds):
            if r > 0:
                p = clip_behaviour(mean + std * rng.standard_normal((p.shape[0], p.shape[1])), scene.lanes, v_max, m)
            xi, lam, total, cost = jax.device_get(_round(self.planner, scene_d, jnp.asarray(p, self.dtype)))
            cost = np.where(np.isfinite(cost), cost, np.inf)
            order = np.argsort(cost, kind="stable")
            i = int(order[0])
            if best is None or cost[i] < best[0]:
                best = (float(cost[i]), np.asarray(xi[i], np.float64), p[i].copy(), np.asarray(lam[i], np.float64),
                        float(total[i]))
            elite = p[order[: self.cem.elites]]
            mean = elite.mean(axis=0)
            std = elite.std(axis=0)
            std[:m] = np.maximum(std[:m], self.cem.min_std_speed)
            std[m:] = np.maximum(std[m:], self.cem.min_std_offset)
        _, xi, p_best, lam, residual = best
        if not np.all(np.isfinite(xi)):
            raise FloatingPointError("cem: the projection produced non-finite values")
        return PlanOutput(xi=xi, candidates=None, residual=residual, info={"behaviour": p_best, "multipliers": lam})

    def describe(self) -> dict[str, Any]:
        return super().describe() | {"cem": self.cem.to_dict()}
