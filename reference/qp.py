"""Independent solves of the behavioural QP with general-purpose solvers (OSQP, Clarabel).

    minimize 1/2 xi^T Q xi + q^T xi   subject to   A xi = b,     q = L p,  b = b(ego)

Q, L, A come from ``diffproj.qp.qp_matrices``: only the problem *data* is shared with the
JAX solver, never its solution maps P, B. The cvxpy problem is built once per
(solver, configs) with ``q`` and ``b`` as Parameters and re-solved for every input, so a
solve costs one canonicalisation-free parameter update plus the solver itself.

Q is only positive *semi*-definite (a constant shift of x(t) costs nothing; the equality
x(0) = 0 fixes it), so cvxpy's eigenvalue check is skipped with ``psd_wrap``.

The cached problems are mutated on every call: do not share them between threads.
"""

from __future__ import annotations

import functools
import time
from typing import NamedTuple

import cvxpy as cp
import numpy as np

from diffproj.config import BasisConfig, BehaviourConfig
from diffproj.qp import qp_matrices

from verify.common import equality_rhs_np

SOLVERS = ("OSQP", "CLARABEL")

# OSQP: tight tolerances, polishing (an exact equality-constrained KKT solve on the
# detected active set) and an iteration cap far above what the problem needs (75 measured).
# With OSQP's default 3 refinement steps the polished point is rejected here (status_polish
# -1, ADMM answer kept, ~3e-11 relative error); 20 steps make it succeed (~4e-14).
OSQP_OPTIONS = {"eps_abs": 1e-9, "eps_rel": 1e-9, "polishing": True, "polish_refine_iter": 20,
                "max_iter": 200_000}
# Clarabel (interior point): tighter than its 1e-8 defaults; it reaches them in ~10 steps.
CLARABEL_OPTIONS = {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10, "max_iter": 200}


class ReferenceResult(NamedTuple):
    """One reference solve. xi (22,) float64; nu (7,) equality multipliers with the JAX sign
    convention (Q xi + q + A^T nu = 0), or None when the solver gave none; status: the cvxpy
    status (plus OSQP's polish outcome); iterations: solver iterations; solve_time_s: the
    solver's own time in s (wall time of the whole call if it reports none)."""

    xi: np.ndarray | None
    nu: np.ndarray | None
    status: str
    iterations: int
    solve_time_s: float
    objective: float

    @property
    def success(self) -> bool:
        return self.status.split(" ")[0] == cp.OPTIMAL and self.xi is not None


class _QPProblem(NamedTuple):
    problem: cp.Problem
    xi: cp.Variable
    q: cp.Parameter
    b: cp.Parameter
    equality: cp.Constraint


@functools.lru_cache(maxsize=8)
def _build(basis_config: BasisConfig, behaviour_config: BehaviourConfig) -> _QPProblem:
    mats = qp_matrices(basis_config, behaviour_config)
    n2, me = mats.Q.shape[0], mats.A.shape[0]
    xi = cp.Variable(n2, name="xi")
    q = cp.Parameter(n2, name="q")
    b = cp.Parameter(me, name="b")
    Q = np.array(mats.Q)  # writable copy; symmetrise away rounding
    Q = 0.5 * (Q + Q.T)
    equality = np.array(mats.A) @ xi == b
    objective = cp.Minimize(0.5 * cp.quad_form(xi, cp.psd_wrap(Q)) + q @ xi)
    return _QPProblem(cp.Problem(objective, [equality]), xi, q, b, equality)


def qp_problem(basis_config: BasisConfig = BasisConfig(),
               behaviour_config: BehaviourConfig = BehaviourConfig()) -> _QPProblem:
    """The cached cvxpy problem (problem, xi, q, b, equality) for these configs."""
    return _build(basis_config, behaviour_config)


def solve_qp_reference(p, ego, solver: str = "OSQP", *,
                       basis_config: BasisConfig = BasisConfig(),
                       behaviour_config: BehaviourConfig = BehaviourConfig(),
                       options: dict | None = None) -> ReferenceResult:
    """Solve the behavioural QP for input p (8,) [v1..v4 m/s, y1..y4 m] and ego (4,)
    [vx, vy m/s, ax, ay m/s^2] with ``solver`` in {"OSQP", "CLARABEL"}.

    ``options`` override the defaults above. Solves are cold (no warm start from the
    previous call), so iteration counts do not depend on call order. Never raises on a
    solver failure: the status says what happened and xi/nu are None.
    """
    name = solver.upper()
    if name not in SOLVERS:
        raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
    mats = qp_matrices(basis_config, behaviour_config)
    prob = _build(basis_config, behaviour_config)
    p = np.asarray(p, dtype=np.float64)
    ego = np.asarray(ego, dtype=np.float64)
    prob.q.value = mats.L @ p
    prob.b.value = equality_rhs_np(ego, behaviour_config)
    opts = dict(OSQP_OPTIONS if name == "OSQP" else CLARABEL_OPTIONS)
    opts.update(options or {})
    start = time.perf_counter()
    try:
        prob.problem.solve(solver=name, warm_start=False, **opts)
    except cp.error.SolverError as exc:
        return ReferenceResult(None, None, f"solver_error: {exc}", 0,
                               time.perf_counter() - start, float("nan"))
    wall = time.perf_counter() - start
    stats = prob.problem.solver_stats
    status = str(prob.problem.status)
    if name == "OSQP" and stats.extra_stats is not None:
        polish = getattr(stats.extra_stats.info, "status_polish", None)
        status += f" (polish={polish})"  # 1: polished, 0: not attempted, -1: failed
    xi = None if prob.xi.value is None else np.array(prob.xi.value, dtype=np.float64)
    dual = prob.equality.dual_value
    # cvxpy's Lagrangian is f + y^T (A xi - b) for "A xi == b": y is already our nu.
    nu = None if dual is None else np.array(dual, dtype=np.float64).reshape(-1)
    iters = int(stats.num_iters) if stats.num_iters is not None else 0
    solve_time = float(stats.solve_time) if stats.solve_time is not None else wall
    objective = float(prob.problem.value) if prob.problem.value is not None else float("nan")
    return ReferenceResult(xi, nu, status, iters, solve_time, objective)
