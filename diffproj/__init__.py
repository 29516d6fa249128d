"""diffproj: learned behavioural inputs through a batched, differentiable projection."""

from ._xla import configure_cpu
from .behaviour import constant_behaviour, default_grid
from .config import (AdmmConfig, BasisConfig, BehaviourConfig, ExecutionConfig, PlannerConfig, ProblemConfig,
                     ProjectionConfig, SelectionConfig, VehicleConfig)
from .feasibility import InfeasibleSceneError, check_feasible, infeasibility_reasons
from .planner import Planner, PlanResult, positions
from .projection import ProjectionSolver, ProjectionState, Residuals, project_batch
from .qp import BehaviouralQP
from .scene import Scene, SceneError, make_scene
from .scene_json import SceneSpec, load_scenes

__all__ = [
    "configure_cpu",
    "BasisConfig", "BehaviourConfig", "PlannerConfig", "ProjectionConfig", "ProblemConfig", "AdmmConfig",
    "ExecutionConfig", "SelectionConfig",
    "VehicleConfig", "Planner", "PlanResult", "ProjectionSolver", "ProjectionState", "Residuals",
    "project_batch", "BehaviouralQP", "Scene", "SceneError", "SceneSpec", "load_scenes",
    "make_scene", "default_grid", "constant_behaviour", "InfeasibleSceneError", "check_feasible",
    "infeasibility_reasons", "positions",
]
__version__ = "0.1.0"
