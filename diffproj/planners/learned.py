"""MPC-Supervised (CVAE) and MPC-Self-Supervised (MLP): learned behavioural inputs and
multipliers, projected by the shared solver and selected like every other planner.

Supervised: B latent samples z ~ N(0, I) are decoded with the observation into (p, lam).
Self-supervised: the MLP gives the mean (p, lam); the B samples are p + sigma eps with a
constant diagonal sigma (``speed_std``, ``offset_std``), all starting from lam. With
``shift_std`` = (s_v, s_y) > 0 (either network) each sample also gets one speed shift s_v
delta_v (m/s) added to all its speed inputs and one lateral shift s_y delta_y (m) added to all
its offsets, delta ~ N(0, I) (for the MLP a constant covariance diag(sigma^2) + s_v^2 1 1^T +
s_y^2 1 1^T), so that the batch holds whole faster, slower and other-lane versions of the
network's plans. With
``grid_share`` > 0 the batch's first G rows are the road-wide grid of the grid planner
(``behaviour.road_grid``, about grid_share x B rows, zero multipliers) and the network gives
the other B - G: a mixed sampler, so that the batch keeps the grid's stops and lane offsets
where the network proposes none (docs/results.md). The
``-noproj`` names load the ablation networks, trained without the projection layer; they
drive with the same projection at inference, so only the training differs.

A planning step is one jitted function, ``_learned_step``: network -> clip -> QP ->
projection -> selection (``Planner.plan_step``), fed the observation computed on the host
and fetched with one ``jax.device_get``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..behaviour import clip_behaviour, road_grid, road_grid_size
from ..config import PlannerConfig
from ..planner import Planner
from ..scene import Scene, validate_scene
from .base import PlanOutput, ProjectionPlanner, Proposal, StepContext


class LearnedModel(NamedTuple):
    """A trained network as the learned planners take it (``diffproj.learn.weights.
    load_planner_model`` reads one from disk): planners/ never imports learn/."""

    network: Any  # CVAE (decode(z, obs) -> (p, lam)) or BehaviourMLP (obs -> (p, lam))
    meta: dict  # the weights' .json description (kind, model config, sha256, ...)
    path: Path  # the .eqx file it came from
    observe: Callable  # (scene, max_obstacles) -> (observation, mask): the network's input


def _shifted(p, key, shift):
    """p (B, 2m) plus s_v delta_v on every speed input and s_y delta_y on every offset of each
    row, one (delta_v, delta_y) ~ N(0, I) per row from ``fold_in(key, 1)``; shift = (s_v, s_y)
    static floats; p itself (the same array) when both are 0."""
    s_v, s_y = shift
    if not (s_v or s_y):
        return p
    batch, m = p.shape[0], p.shape[-1] // 2
    delta = jax.random.normal(jax.random.fold_in(key, 1), (batch, 2)).astype(p.dtype)
    return p + jnp.concatenate([jnp.broadcast_to(s_v * delta[:, :1], (batch, m)),
                                jnp.broadcast_to(s_y * delta[:, 1:], (batch, m))], axis=1)


def _sample_cvae(network, obs, key, batch: int, std, dtype):
    """(p (B, 2m), lam (B, 2n)) in ``dtype``: B latent draws decoded with the observation,
    each with the shared shifts of ``std`` = (unused, (s_v, s_y)) (``_shifted``)."""
    z = jax.random.normal(key, (batch, network.config.latent))
    p, lam = jax.vmap(network.decode, in_axes=(0, None))(z, obs)
    return _shifted(p.astype(dtype), key, std[1]), lam.astype(dtype)


def _sample_mlp(network, obs, key, batch: int, std, dtype):
    """(p (B, 2m), lam (B, 2n)) in ``dtype``: the mean p and B - 1 draws around it, all with
    the network's multipliers. ``std`` = (sigma (2m,), (s_v, s_y)): p + sigma eps, eps ~ N(0, I)
    per input, plus the shared shifts (``_shifted``, from another key, so that zero shifts give
    the diagonal sampler's draws exactly); row 0 stays the mean."""
    sigma, shift = std
    p_mean, lam = network(obs)
    p_mean = p_mean.astype(dtype)
    eps = jax.random.normal(key, (batch, p_mean.shape[-1])).astype(dtype)
    p = _shifted(p_mean[None, :] + jnp.asarray(sigma, dtype)[None, :] * eps, key, shift)
    p = p.at[0].set(p_mean)
    return p, jnp.broadcast_to(lam.astype(dtype), (batch, lam.shape[-1]))


def _key(seed_step):
    return jax.random.fold_in(jax.random.PRNGKey(seed_step[0]), seed_step[1])


def check_grid_share(share) -> float:
    """``share`` as a float in [0, 1), or ValueError naming the option."""
    try:
        value = float(share)
    except (TypeError, ValueError):
        raise ValueError(f"grid_share must be a number in [0, 1), got {share!r}") from None
    if not 0.0 <= value < 1.0:
        raise ValueError(f"grid_share must be in [0, 1), got {share!r}")
    return value


def check_shift_std(value) -> tuple[float, float]:
    """``value`` ((s_v, s_y) or "s_v,s_y") as two finite floats >= 0 (m/s, m), or ValueError
    naming the option."""
    parts = value.split(",") if isinstance(value, str) else value
    try:
        pair = tuple(float(v) for v in parts)
    except (TypeError, ValueError):
        pair = ()
    if len(pair) != 2 or not all(np.isfinite(v) and v >= 0.0 for v in pair):
        raise ValueError(f"shift_std must be two finite numbers >= 0 (speed m/s, offset m), got {value!r}")
    return pair


def shift_std_problem(planners, shift, *, option: str = "shift_std") -> str | None:
    """One line when shifts ``shift`` (s_v, s_y) other than (0, 0) are asked for planners
    ``planners`` (names) that are not learned, else None."""
    from . import LEARNED_NAMES

    if not any(shift):
        return None
    others = [p for p in planners if p not in LEARNED_NAMES]
    if others:
        return f"{option} applies to the learned planners {list(LEARNED_NAMES)} only, not to {others}"
    return None


def grid_share_problem(planners, share: float, batch: int, *, option: str = "grid_share") -> str | None:
    """One line when a share ``share`` > 0 of the batch from the grid is asked for planners
    ``planners`` (names) that are not all learned, or leaves no network sample in a batch of
    ``batch``, else None. ``option`` names the setting in the message."""
    from . import LEARNED_NAMES

    if not share:
        return None
    others = [p for p in planners if p not in LEARNED_NAMES]
    if others:
        return f"{option} applies to the learned planners {list(LEARNED_NAMES)} only, not to {others}"
    if grid_rows(share, batch) >= batch:
        return f"{option} {share}: leaves no network sample in a batch of {batch}"
    return None


def grid_rows(share: float, batch: int) -> int:
    """G, the road-wide grid's rows in a mixed batch of B = ``batch``: ``road_grid`` of
    round(share x B) rows, which keeps whole speeds x offsets (so G may be a little less)."""
    rows = int(round(share * batch))
    return road_grid_size(rows) if rows >= 1 else 0


def _mixed(sample, network, obs, seed_step, grid, batch: int, std, dtype):
    """(p (B, 2m), lam (B, 2n)): the grid rows ``grid`` (G, 2m) first, with zero multipliers,
    then B - G samples of the network."""
    if grid is None:
        return sample(network, obs, _key(seed_step), batch, std, dtype)
    g = grid.shape[0]
    p, lam = sample(network, obs, _key(seed_step), batch - g, std, dtype)
    return (jnp.concatenate([grid.astype(dtype), p]),
            jnp.concatenate([jnp.zeros((g, lam.shape[-1]), dtype), lam]))


@eqx.filter_jit
def _learned_step(planner: Planner, sample, network, obs, seed_step, scene: Scene, last_anchor, safety, grid,
                  batch: int, std):
    """(PlanResult, anchors and multipliers finite) of one step, all on the device: samples
    (p, lam) from the network (after the grid rows), clips p, solves the QP, puts the warm
    start and the safety candidates in place, projects and selects. dtype: the scene's."""
    dtype = scene.ego.dtype
    p, lam = _mixed(sample, network, obs, seed_step, grid, batch, std, dtype)
    result = planner.plan_step(scene, p, lam0=lam, clip=True, last_anchor=last_anchor, safety=safety)
    return result, jnp.all(jnp.isfinite(result.xi_star)) & jnp.all(jnp.isfinite(lam))


@eqx.filter_jit
def _learned_proposal(planner: Planner, sample, network, obs, seed_step, scene: Scene, grid, batch: int, std):
    """(clipped QP anchors (B, 2n), multipliers (B, 2n)): ``_learned_step`` up to the QP."""
    p, lam = _mixed(sample, network, obs, seed_step, grid, batch, std, scene.ego.dtype)
    return planner.behaviour_anchors(scene, p, clip=True), lam


class _LearnedPlanner(ProjectionPlanner):
    kind = "cvae"
    _sample = staticmethod(_sample_cvae)

    def __init__(self, config: PlannerConfig, batch: int, *, model: LearnedModel, dtype: str = "float32",
                 name: str | None = None, grid_share: float = 0.0, shift_std=(0.0, 0.0)) -> None:
        super().__init__(config, batch, dtype=dtype)
        if name is not None:
            self.name = name
        self.grid_share = check_grid_share(grid_share)
        self.shift_std = check_shift_std(shift_std)
        problem = grid_share_problem((), self.grid_share, batch)  # no other planners: only the rows
        if problem:
            raise ValueError(f"planner {self.name!r}: {problem}")
        if model.meta.get("kind") != self.kind:
            raise ValueError(f"planner {self.name!r} needs a {self.kind!r} network, got {model.meta.get('kind')!r}")
        mismatch = model.network.config.shape_mismatch(config)
        if mismatch:
            raise ValueError(f"planner {self.name!r}: the network {model.path} does not fit the planner "
                             f"configuration ({'; '.join(mismatch)})")
        self.model, self.weights_meta, self.weights_path = model.network, model.meta, Path(model.path)
        self.observe = model.observe

    def _std(self):
        return np.zeros(self.config.behaviour.num_inputs), self.shift_std

    def grid_inputs_count(self) -> int:
        """G, the rows of the road-wide grid in this planner's batch (``grid_rows``)."""
        return grid_rows(self.grid_share, self.batch)

    def grid_inputs(self, scene: Scene) -> np.ndarray | None:
        """(G, 2m) float64 the batch's rows from the road-wide grid (``behaviour.road_grid`` of
        ``grid_share`` x B rows, clipped), or None when there are none."""
        if not self.grid_inputs_count():
            return None
        rows = int(round(self.grid_share * self.batch))
        v_max, m = self.config.projection.problem.v_max, self.config.behaviour.num_segments
        return clip_behaviour(road_grid(scene, rows, v_max, config=self.config.behaviour), scene.lanes, v_max, m)

    def sample_kind(self, index: int, batch: int) -> str:
        """As ``ProjectionPlanner.sample_kind``, with ``grid`` for the road-wide grid's rows
        0 .. G - 1 of a mixed batch (the fixed rows at the end take precedence)."""
        kind = super().sample_kind(index, batch)
        return "grid" if kind == "sampler" and index < grid_rows(self.grid_share, batch) else kind

    def _grid(self, scene: Scene):
        grid = self.grid_inputs(scene)
        return None if grid is None else jnp.asarray(grid, self.dtype)

    def _inputs(self, scene: Scene, context: StepContext):
        obs, _ = self.observe(scene, self.config.projection.problem.max_obstacles)
        return jnp.asarray(obs, jnp.float32), jnp.asarray([self.seed, context.step], jnp.uint32)

    def anchors(self, scene: Scene, context: StepContext) -> Proposal:
        """The clipped QP anchors and the network's multipliers, as ``plan`` computes them."""
        obs, seed_step = self._inputs(scene, context)
        xi_star, lam = _learned_proposal(self.planner, self._sample, self.model, obs, seed_step,
                                         self.device_scene(scene), self._grid(scene), self.batch, self._std())
        return Proposal(*jax.device_get((xi_star, lam)))

    def plan(self, scene: Scene, context: StepContext) -> PlanOutput:
        validate_scene(scene, name=self.name, max_obstacles=self.config.projection.problem.max_obstacles)
        obs, seed_step = self._inputs(scene, context)
        last = self.warm_anchor(scene, context, self.batch)
        safety = self.safety_inputs(scene)
        last, safety = (None if a is None else jnp.asarray(a, self.dtype) for a in (last, safety))
        result, finite = jax.device_get(_learned_step(
            self.planner, self._sample, self.model, obs, seed_step, self.device_scene(scene),
            last, safety, self._grid(scene), self.batch, self._std()))
        if not finite:
            raise FloatingPointError(f"{self.name}: non-finite anchors or multipliers")
        return self.output(result)

    def describe(self) -> dict[str, Any]:
        grid = self.grid_inputs_count()
        return super().describe() | {"weights": self.weights_path.name,
                                     "weights_sha256": self.weights_meta.get("sha256", "")[:12]} | (
                                         {"grid_share": self.grid_share, "grid_rows": grid} if grid else {}) | (
            # the shifts only when set, so that records driven before they existed keep their settings
            {"shift_std": {"speed_mps": self.shift_std[0], "offset_m": self.shift_std[1]}} if any(self.shift_std)
            else {})


class SupervisedPlanner(_LearnedPlanner):
    name = "supervised"
    kind = "cvae"


class SelfSupervisedPlanner(SupervisedPlanner):
    name = "self-supervised"
    kind = "mlp"
    _sample = staticmethod(_sample_mlp)
    speed_std = 2.0  # m/s
    offset_std = 1.0  # m

    def _std(self):
        m = self.config.behaviour.num_segments
        return np.concatenate([np.full(m, self.speed_std), np.full(m, self.offset_std)]), self.shift_std

    def describe(self) -> dict[str, Any]:
        return super().describe() | {"speed_std_mps": self.speed_std, "offset_std_m": self.offset_std}
