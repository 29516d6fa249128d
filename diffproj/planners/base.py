"""The interface every driving planner implements, and the shared projection machinery.

A planner turns a ``Scene`` (plus the step context) into one chosen trajectory. Planners that
use the projection (Grid, Batch-MPC, the learned ones) derive from ``ProjectionPlanner`` and
only say where their anchors come from; they all call the one ``Planner.plan_anchors``.
"""

from __future__ import annotations

import abc
from typing import Any, ClassVar, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..config import PlannerConfig
from ..planner import Planner
from ..safety import SAFETY_KINDS, safety_behaviours, safety_rows
from ..scene import Scene, validate_scene
from .warm_start import shift_plan


class StepContext(NamedTuple):
    step: int  # planning step index in the episode
    dt: float  # s until the next planning step
    displacement: np.ndarray  # (2,) m the ego moved since the previous step (zeros at step 0)


class Proposal(NamedTuple):
    """What a ``ProjectionPlanner`` proposes for one step: the anchors, and optionally the
    projection's initial multipliers."""

    xi_star: Any  # (B, 2n) anchors xi* (QP solutions or other trajectories), or None with behaviour
    lam0: Any = None  # (B, 2n) initial coefficient-space multipliers, or None (zeros)
    behaviour: Any = None  # (B, 2m) behavioural inputs whose QP runs inside the step's jit


class PlanOutput(NamedTuple):
    xi: np.ndarray  # (2n,) chosen trajectory coefficients, float64
    candidates: np.ndarray | None  # (B, 2n) the batch it was chosen from (for pictures)
    residual: float  # constraint residual c_res of the chosen trajectory
    info: dict[str, Any]


class MotionPlanner(abc.ABC):
    """One driving planner. ``reset`` before each episode; ``plan`` once per policy step."""

    name: ClassVar[str] = "planner"

    def __init__(self, config: PlannerConfig, batch: int, *, dtype: str = "float32") -> None:
        if batch < 1:
            raise ValueError(f"{type(self).__name__}: batch must be >= 1, got {batch}")
        self.config = config
        self.batch = int(batch)
        self.dtype = np.dtype(dtype)
        self.seed = 0

    def reset(self, seed: int) -> None:
        """Forget the previous episode; ``seed`` fixes any sampling in this one."""
        self.seed = int(seed)

    @abc.abstractmethod
    def plan(self, scene: Scene, context: StepContext) -> PlanOutput:
        """Choose a trajectory for ``scene`` (ego-centred, road frame)."""

    def warm_up(self) -> None:
        """Plan once on a simple scene (compiles the jitted parts), then forget it."""
        from ..scene import make_scene

        scene = make_scene(lanes=(-1.0, 13.0), ego=(10.0, 0.0, 0.0, 0.0), obstacles=[(30.0, 0.0, 10.0, 0.0)],
                           max_obstacles=self.config.projection.problem.max_obstacles)
        for step in range(2):  # the first step, and one with the previous plan to warm start from
            self.plan(scene, StepContext(step=step, dt=0.2, displacement=np.array([2.0, 0.0]) * step))
        self.reset(self.seed)

    def describe(self) -> dict[str, Any]:
        """Settings that define this planner's results (stored with every record)."""
        return {"name": self.name, "batch": self.batch, "dtype": self.dtype.name,
                "iterations": self.config.projection.admm.iterations}


@eqx.filter_jit
def _plan_jit(planner: Planner, scene: Scene, inputs, lam0, last, safety, from_behaviour: bool):
    """One planning step in one jit, so it makes a single transfer to the host: from
    behavioural inputs (their QP runs here) or from anchors, with the warm start ``last``
    (2n,) and the safety candidates ``safety`` (S, 2m) in place (``Planner.place_rows``)."""
    if from_behaviour:
        return planner.plan_step(scene, inputs, lam0=lam0, last_anchor=last, safety=safety)
    return planner.plan_anchors(scene, inputs, lam0=lam0, last_anchor=last, safety=safety)


class ProjectionPlanner(MotionPlanner):
    """Planners whose samples are anchors projected by the shared solver.

    With ``warm_start`` the last sample of each batch is replaced by the previous step's
    choice, shifted to the current step (``shift_plan``): the planner can keep a plan it
    already found instead of rediscovering it from its samples.
    """

    warm_start: bool = False

    def __init__(self, config: PlannerConfig, batch: int, *, dtype: str = "float32",
                 warm_start: bool | None = None) -> None:
        super().__init__(config, batch, dtype=dtype)
        self.planner = Planner(config)
        if warm_start is not None:
            self.warm_start = bool(warm_start)
        self._previous: np.ndarray | None = None

    def reset(self, seed: int) -> None:
        super().reset(seed)
        self._previous = None

    @abc.abstractmethod
    def anchors(self, scene: Scene, context: StepContext) -> Proposal:
        """The ``Proposal`` (anchors, optional multipliers) for this step."""

    def warm_anchor(self, scene: Scene, context: StepContext, batch: int) -> np.ndarray | None:
        """(2n,) float64 the previous step's choice shifted to this step, when warm starting
        a batch of more than one sample (it replaces the batch's last anchor); else None."""
        if not (self.warm_start and self._previous is not None and batch > 1):
            return None
        return shift_plan(self._previous, context.dt, context.displacement, scene.ego,
                          self.config.basis, self.config.behaviour)

    def device_scene(self, scene: Scene) -> Scene:
        """The scene's arrays in the planner's dtype."""
        return Scene(*(np.asarray(a, self.dtype) for a in scene))

    def safety_inputs(self, scene: Scene) -> np.ndarray | None:
        """(S, 2m) float64 the safety candidates' behavioural inputs for this step
        (``safety.safety_behaviours``), or None when they are off or the batch is too small."""
        if not self.config.safety.candidates or not safety_rows(self.batch):
            return None
        return safety_behaviours(scene, self.config.safety, self.config.behaviour)

    def plan(self, scene: Scene, context: StepContext) -> PlanOutput:
        validate_scene(scene, name=self.name, max_obstacles=self.config.projection.problem.max_obstacles)
        proposal = self.anchors(scene, context)
        # behavioural inputs: their QP runs inside the step's jit
        from_behaviour = proposal.behaviour is not None
        inputs = np.array(proposal.behaviour if from_behaviour else proposal.xi_star, dtype=np.float64)
        lam0 = None if proposal.lam0 is None else np.array(proposal.lam0, dtype=np.float64)
        last = self.warm_anchor(scene, context, inputs.shape[0])
        safety = self.safety_inputs(scene)
        if not all(np.all(np.isfinite(a)) for a in (inputs, lam0, last, safety) if a is not None):
            raise FloatingPointError(f"{self.name}: non-finite anchors, behavioural inputs or multipliers")
        device = (None if a is None else jnp.asarray(a, self.dtype) for a in (inputs, lam0, last, safety))
        result = _plan_jit(self.planner, self.device_scene(scene), *device, from_behaviour)
        return self.output(jax.device_get(result))

    def output(self, result) -> PlanOutput:
        """The ``PlanOutput`` of a planning step's ``PlanResult`` (already on the host)."""
        xi = np.asarray(result.xi, dtype=np.float64)
        if not np.all(np.isfinite(xi)):
            raise FloatingPointError(f"{self.name}: the projection produced non-finite values")
        index = int(result.selection.index)
        chosen = xi[index]
        total = np.asarray(result.history.total)[:, -1]
        kind = self.sample_kind(index, total.shape[0])
        self._previous = chosen
        feasible = int(np.sum(total <= self.config.selection.feasible_residual))
        return PlanOutput(xi=chosen, candidates=xi, residual=float(total[index]),
                          info={"index": index, "residual_median": float(np.median(total)),
                                "best_residual": float(np.min(total)), "feasible": feasible,
                                "batch": int(total.shape[0]), "kind": kind})

    def sample_kind(self, index: int, batch: int) -> str:
        """What row ``index`` of a batch of ``batch`` is (called before the step's choice is
        kept): ``warm`` (the shifted previous plan), ``safety-follow``, ``safety-slower``,
        ``safety-stop`` (``Planner.place_rows``) or ``sampler`` (the planner's own samples)."""
        if self.warm_start and self._previous is not None and batch > 1 and index == batch - 1:
            return "warm"
        rows = safety_rows(batch)
        if self.config.safety.candidates and index in rows:
            return SAFETY_KINDS[index - rows.start]
        return "sampler"

    def describe(self) -> dict[str, Any]:
        return super().describe() | {"warm_start": self.warm_start}
