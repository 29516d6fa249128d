"""MPC-Supervised (CVAE) and MPC-Self-Supervised (MLP): learned behavioural inputs and
multipliers, projected by the shared solver and selected like every other planner.

Supervised: B latent samples z ~ N(0, I) are decoded with the observation into (p, lam).
Self-supervised: the MLP gives the mean (p, lam); the B samples are p + sigma eps with a
constant diagonal sigma (``speed_std``, ``offset_std``), all starting from lam. The
``-noproj`` names load the ablation networks, trained without the projection layer; they
drive with the same projection at inference, so only the training differs.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..behaviour import clip_behaviour
from ..config import PlannerConfig
from ..scene import Scene, to_observation
from .base import ProjectionPlanner, StepContext


class LearnedModel(NamedTuple):
    """A trained network as the learned planners take it (``diffproj.learn.weights.
    load_planner_model`` reads one from disk): planners/ never imports learn/."""

    network: Any  # CVAE (decode(z, obs) -> (p, lam)) or BehaviourMLP (obs -> (p, lam))
    meta: dict  # the weights' .json description (kind, model config, sha256, ...)
    path: Path  # the .eqx file it came from


@eqx.filter_jit
def _decode(model, z, obs):
    return jax.vmap(model.decode, in_axes=(0, None))(z, obs)


@eqx.filter_jit
def _mean(model, obs):
    return model(obs)


class _LearnedPlanner(ProjectionPlanner):
    kind = "cvae"

    def __init__(self, config: PlannerConfig, batch: int, *, model: LearnedModel, dtype: str = "float32",
                 name: str | None = None) -> None:
        super().__init__(config, batch, dtype=dtype)
        if name is not None:
            self.name = name
        if model.meta.get("kind") != self.kind:
            raise ValueError(f"planner {self.name!r} needs a {self.kind!r} network, got {model.meta.get('kind')!r}")
        self.model, self.weights_meta, self.weights_path = model.network, model.meta, Path(model.path)

    def _key(self, context: StepContext):
        return jax.random.fold_in(jax.random.PRNGKey(self.seed), context.step)

    def describe(self) -> dict[str, Any]:
        return super().describe() | {"weights": self.weights_path.name,
                                     "weights_sha256": self.weights_meta.get("sha256", "")[:12]}


class SupervisedPlanner(_LearnedPlanner):
    name = "supervised"
    kind = "cvae"

    def anchors(self, scene: Scene, context: StepContext):
        obs, _ = to_observation(scene)
        z = jax.random.normal(self._key(context), (self.batch, self.model.config.latent))
        p, lam = _decode(self.model, z, jnp.asarray(obs, jnp.float32))
        return self._anchors_from(np.asarray(p, np.float64), np.asarray(lam, np.float64), scene)

    def _anchors_from(self, p, lam, scene):
        """QP anchors for inputs p (B, 2m); speeds are clipped to [0, v_max] and offsets to
        the lane bounds, the ranges every hand-made sampler uses (unclipped MLP samples put
        the ego on the road edge: 7 of 10 episodes off-road at density 1.5)."""
        p = clip_behaviour(p, scene.lanes, self.config.projection.v_max, self.config.behaviour.num_segments)
        xi_star = np.asarray(self.planner.qp.solve(p, np.asarray(scene.ego, np.float64)))
        return xi_star, lam


class SelfSupervisedPlanner(SupervisedPlanner):
    name = "self-supervised"
    kind = "mlp"
    speed_std = 2.0  # m/s
    offset_std = 1.0  # m

    def anchors(self, scene: Scene, context: StepContext):
        obs, _ = to_observation(scene)
        p_mean, lam = _mean(self.model, jnp.asarray(obs, jnp.float32))
        m = self.config.behaviour.num_segments
        std = np.concatenate([np.full(m, self.speed_std), np.full(m, self.offset_std)])
        eps = np.asarray(jax.random.normal(self._key(context), (self.batch, 2 * m)), np.float64)
        p = np.asarray(p_mean, np.float64)[None, :] + std[None, :] * eps
        p[0] = np.asarray(p_mean, np.float64)  # the mean itself is always a candidate
        lam = np.repeat(np.asarray(lam, np.float64)[None, :], self.batch, axis=0)
        return self._anchors_from(p, lam, scene)

    def describe(self) -> dict[str, Any]:
        return super().describe() | {"speed_std_mps": self.speed_std, "offset_std_m": self.offset_std}
