"""The projection of trajectory coefficients onto the feasible set, one concept per module
(lowest first: each imports only the ones before it):

- ``ipm``: a small dense interior-point QP solver (the polish's convex subproblems);
- ``problem``: the problem's constants (``projection_matrices``), its per-problem data, the
  constraint violation (``Residuals``) and the constraint functions;
- ``state``: the ADMM duals, the packed loop carry, ``SolverState`` and the results;
- ``iteration``: one ADMM iteration on the packed carry, the loop's scan;
- ``polish``: the SCP polish to a KKT point (``polish``, ``run_polished``);
- ``admm``: ``ProjectionSolver`` (hyperparameters; init / step / run / solve);
- ``batch``: ``project_batch``, split across the host CPU devices.

The names below are re-exported, so ``from diffproj.projection import X`` works for each.
"""

from ..obstacles import predict_obstacles
from .admm import ProjectionSolver
from .batch import _host_shards, _split_projection, project_batch
from .polish import POLISH_STARTS, PolishResult, best_start, polish_tier
from .problem import ProjectionMatrices, Residuals, obstacle_metric, projection_matrices
from .state import Duals, ProjectionState, SolveResult, SolverState, SolveStatus

__all__ = [
    "ProjectionSolver", "project_batch", "POLISH_STARTS", "PolishResult", "best_start", "polish_tier",
    "ProjectionMatrices", "Residuals", "obstacle_metric", "projection_matrices", "Duals", "ProjectionState",
    "SolveResult", "SolverState", "SolveStatus", "predict_obstacles", "_host_shards", "_split_projection",
]
