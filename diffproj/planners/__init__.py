"""Driving planners behind one interface (``MotionPlanner``) and a name registry."""

from __future__ import annotations

from ..config import PlannerConfig
from .base import MotionPlanner, PlanOutput, ProjectionPlanner, StepContext
from .batch_mpc import BatchMPCConfig, BatchMPCPlanner
from .grid import GridConfig, GridPlanner
from .mppi import MPPIConfig, MPPIPlanner

LEARNED_NAMES = ("supervised", "self-supervised", "supervised-noproj", "self-supervised-noproj")
PLANNER_NAMES = ("grid", "batch", "mppi") + LEARNED_NAMES + ("cem", "idm")


def make_planner(name: str, config: PlannerConfig, batch: int, *, mppi_iterations: int = 10,
                 dtype: str = "float32", model=None, sampler: str = "road", grid_share: float = 0.0,
                 shift_std=(0.0, 0.0)) -> MotionPlanner:
    """The planner called ``name`` on the command line. The learned ones need ``model``, a
    loaded network (``planners.learned.LearnedModel``; ``diffproj.learn.weights.
    load_planner_model(name)`` reads the shipped CPU-preset weights or a given file).
    ``sampler`` picks the grid of ``grid``, ``batch`` and ``cem``: ``road`` (speeds 0 to v_max)
    or ``published``. ``grid_share``: the learned planners' share of the batch taken from the
    road-wide grid (``planners.learned``); the other planners take no such share. ``shift_std``:
    the learned planners' shared speed and lateral shifts per sample (m/s, m; ``planners.learned``)."""
    if grid_share and name not in LEARNED_NAMES:
        from .learned import grid_share_problem

        raise ValueError(grid_share_problem([name], grid_share, batch))
    from .learned import check_shift_std, shift_std_problem

    shift_std = check_shift_std(shift_std)
    problem = shift_std_problem([name], shift_std)
    if problem:
        raise ValueError(problem)
    if name == "grid":
        return GridPlanner(config, batch, dtype=dtype, grid=GridConfig(sampler=sampler))
    if name == "batch":
        return BatchMPCPlanner(config, batch, dtype=dtype, batch_mpc=BatchMPCConfig(sampler=sampler))
    if name == "mppi":
        return MPPIPlanner(config, batch, dtype=dtype, mppi=MPPIConfig(iterations=mppi_iterations))
    if name in LEARNED_NAMES:
        from .learned import SelfSupervisedPlanner, SupervisedPlanner

        if model is None:
            raise ValueError(f"planner {name!r} needs its trained network: "
                             "model=diffproj.learn.weights.load_planner_model(name)")
        cls = SupervisedPlanner if name.startswith("supervised") else SelfSupervisedPlanner
        return cls(config, batch, dtype=dtype, model=model, name=name, grid_share=grid_share, shift_std=shift_std)
    if name == "cem":
        from .cem import CEMPlanner

        return CEMPlanner(config, batch, dtype=dtype, sampler=sampler)
    if name == "idm":
        from .idm import IDMPlanner

        return IDMPlanner(config, batch, dtype=dtype)
    raise ValueError(f"unknown planner {name!r}; known planners are {list(PLANNER_NAMES)}")


__all__ = ["MotionPlanner", "PlanOutput", "ProjectionPlanner", "StepContext", "GridPlanner", "GridConfig",
           "BatchMPCPlanner", "BatchMPCConfig", "MPPIPlanner", "MPPIConfig", "make_planner", "PLANNER_NAMES", "LEARNED_NAMES"]
