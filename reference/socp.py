"""Obstacle-free projection as a second-order cone program, solved by Clarabel.

    minimize   1/2 ||xi - xi*||^2
    subject to A xi = b(ego)
               ||(xd(t), yd(t))||   <= v_max     every sample t   (SOC)
               ||(xdd(t), ydd(t))|| <= a_max     every sample t   (SOC)
               lower <= y(t) <= upper            every sample t   (linear)

with x = W c_x, xd = Wd c_x, ... on the basis' sample grid (``verify.judge``'s basis and
boundary rows, written from their definitions, not diffproj's). The problem is convex, so the
interior-point answer is the certified global optimum of the projection when the scene
has no obstacles and v_min == 0 (a lower speed bound ``||v|| >= v_min`` is a reverse
cone constraint, i.e. non-convex: use reference.ipopt for that).

The cvxpy problem is built once per (configs, v_max, a_max) with xi*, b and the lane
bounds as Parameters. It is mutated on every call: do not share it between threads.
"""

from __future__ import annotations

import functools
import time
from typing import NamedTuple

import cvxpy as cp
import numpy as np

from diffproj.config import BasisConfig, BehaviourConfig, ProjectionConfig

from verify.judge import basis as judge_basis
from verify.judge import equality_matrix, equality_rhs

# Interior-point tolerances, tighter than Clarabel's 1e-8 defaults (reached in ~20-30 steps).
CLARABEL_SOCP_OPTIONS = {"tol_gap_abs": 1e-9, "tol_gap_rel": 1e-9, "tol_feas": 1e-9, "max_iter": 500}


class SOCPResult(NamedTuple):
    """xi (22,) or None; objective 1/2||xi - xi*||^2 (m^2, recomputed from xi in float64);
    status: cvxpy status string; success: status is 'optimal'; iterations: Clarabel
    iterations; solve_time_s: Clarabel's own solve time in s."""

    xi: np.ndarray | None
    objective: float
    status: str
    success: bool
    iterations: int
    solve_time_s: float


class _SOCP(NamedTuple):
    problem: cp.Problem
    xi: cp.Variable
    xi_star: cp.Parameter
    b: cp.Parameter
    lower: cp.Parameter
    upper: cp.Parameter


@functools.lru_cache(maxsize=8)
def _build(basis_config: BasisConfig, behaviour_config: BehaviourConfig,
           v_max: float, a_max: float) -> _SOCP:
    basis = judge_basis(basis_config)  # from the formula, not diffproj's
    A = equality_matrix(basis_config, behaviour_config)
    n = basis.num_coefficients
    W, Wd, Wdd = (np.array(m) for m in (basis.W, basis.Wd, basis.Wdd))
    xi = cp.Variable(2 * n, name="xi")
    xi_star = cp.Parameter(2 * n, name="xi_star")
    b = cp.Parameter(A.shape[0], name="b")
    lower = cp.Parameter(name="lower")
    upper = cp.Parameter(name="upper")
    cx, cy = xi[:n], xi[n:]
    vel = cp.vstack([Wd @ cx, Wd @ cy])  # (2, num)
    acc = cp.vstack([Wdd @ cx, Wdd @ cy])
    y = W @ cy
    constraints = [
        np.array(A) @ xi == b,
        cp.norm(vel, 2, axis=0) <= v_max,
        cp.norm(acc, 2, axis=0) <= a_max,
        y <= upper,
        y >= lower,
    ]
    problem = cp.Problem(cp.Minimize(0.5 * cp.sum_squares(xi - xi_star)), constraints)
    return _SOCP(problem, xi, xi_star, b, lower, upper)


def solve_projection_socp(xi_star, scene, config: ProjectionConfig = ProjectionConfig(), *,
                          basis_config: BasisConfig = BasisConfig(),
                          behaviour_config: BehaviourConfig = BehaviourConfig(),
                          options: dict | None = None) -> SOCPResult:
    """Globally optimal obstacle-free projection of xi* (22,) in ``scene`` (its ego state
    and lane bounds; obstacles are ignored, check the mask yourself).

    Raises ValueError when ``config.problem.v_min > 0`` (non-convex). Solver failures and
    infeasible scenes do not raise: see ``status``/``success``.
    """
    if config.problem.v_min > 0:
        raise ValueError(f"the SOCP reference needs v_min == 0 (got {config.problem.v_min}): "
                         "a lower speed bound is non-convex, use reference.ipopt")
    prob = _build(basis_config, behaviour_config, float(config.problem.v_max), float(config.problem.a_max))
    xi_star = np.asarray(xi_star, dtype=np.float64).reshape(-1)
    prob.xi_star.value = xi_star
    prob.b.value = equality_rhs(scene.ego, behaviour_config)
    lanes = np.asarray(scene.lanes, dtype=np.float64)
    prob.lower.value = float(lanes[0])
    prob.upper.value = float(lanes[1])
    opts = dict(CLARABEL_SOCP_OPTIONS)
    opts.update(options or {})
    start = time.perf_counter()
    try:
        prob.problem.solve(solver=cp.CLARABEL, **opts)
    except cp.error.SolverError as exc:
        return SOCPResult(None, float("nan"), f"solver_error: {exc}", False, 0,
                          time.perf_counter() - start)
    wall = time.perf_counter() - start
    stats = prob.problem.solver_stats
    status = str(prob.problem.status)
    ok = status == cp.OPTIMAL and prob.xi.value is not None
    xi = np.array(prob.xi.value, dtype=np.float64) if prob.xi.value is not None else None
    objective = 0.5 * float(np.sum((xi - xi_star) ** 2)) if xi is not None else float("nan")
    return SOCPResult(xi, objective, status, ok,
                      int(stats.num_iters) if stats.num_iters is not None else 0,
                      float(stats.solve_time) if stats.solve_time is not None else wall)
