"""The behavioural QP rebuilt from its definition, independently of ``diffproj.qp``.

Nothing here reads ``diffproj.qp.qp_matrices`` or ``diffproj.basis``: the Bernstein basis
is expanded from its formula B_{k,n}(s) = C(n, k) s^k (1 - s)^(n - k) into power-series
coefficients and differentiated as a polynomial, and the cost is written term by term as
the paper (and reference-facts.md) state it, with the gains taken from ``BehaviourConfig``:

    x:  w ||Wdd c_x||^2 + sum_s ||Wdd_s c_x - kappa (Wd_s c_x - v_s)||^2
    y:  w ||Wdd c_y||^2 + sum_s ||Wdd_s c_y - kp (W_s c_y - y_s) - kv Wd_s c_y||^2
    subject to x(0) = 0, xd(0) = vx, xdd(0) = ax, y(0) = 0, yd(0) = vy, ydd(0) = ay,
               yd(T) = 0 (when terminal_lateral_velocity)

with W_s the rows of segment s (num / m consecutive samples on linspace(0, T, num)). A
wrong cost matrix, gain or segment split in the JAX QP therefore shows up as a distance
to this solution (``reference.qp`` instead shares Q, L and A with the JAX solver and only
checks its solution map; it is kept as a second line).

The cvxpy problem is built once per configuration with (v, y, b) as Parameters and is
mutated on every call: do not share it between threads.
"""

from __future__ import annotations

import functools
import time
from typing import NamedTuple

import cvxpy as cp
import numpy as np

from diffproj.config import BasisConfig, BehaviourConfig

from verify.judge import bernstein_from_formula  # noqa: F401  (re-exported: the formula lives in verify)

CLARABEL_OPTIONS = {"tol_gap_abs": 1e-11, "tol_gap_rel": 1e-11, "tol_feas": 1e-11, "max_iter": 200}


class IndependentQPResult(NamedTuple):
    """xi (22,) float64 or None; objective: the QP cost above at xi (m^2/s^4 terms);
    status: cvxpy status; solve_time_s: Clarabel's time in s."""

    xi: np.ndarray | None
    objective: float
    status: str
    solve_time_s: float

    @property
    def success(self) -> bool:
        return self.status == cp.OPTIMAL and self.xi is not None


class _Problem(NamedTuple):
    problem: cp.Problem
    cx: cp.Variable
    cy: cp.Variable
    v: cp.Parameter
    y: cp.Parameter
    b: cp.Parameter
    cost: object  # callable (cx, cy, v, y) -> float, NumPy


@functools.lru_cache(maxsize=8)
def _build(basis_config: BasisConfig, behaviour_config: BehaviourConfig) -> _Problem:
    n, T, num = basis_config.degree, float(basis_config.horizon), basis_config.num_samples
    cfg = behaviour_config
    t = np.linspace(0.0, T, num)
    W, Wd, Wdd = bernstein_from_formula(n, T, t)
    segments = np.array_split(np.arange(num), cfg.num_segments)
    w, kappa = cfg.smoothness_weight, cfg.speed_gain
    kp, kv = cfg.lateral_position_gain, cfg.lateral_velocity_gain
    cx, cy = cp.Variable(n + 1, name="c_x"), cp.Variable(n + 1, name="c_y")
    v, y = cp.Parameter(cfg.num_segments, name="v"), cp.Parameter(cfg.num_segments, name="y")
    me = 7 if cfg.terminal_lateral_velocity else 6
    b = cp.Parameter(me, name="b")
    terms = [w * cp.sum_squares(Wdd @ cx), w * cp.sum_squares(Wdd @ cy)]
    for j, rows in enumerate(segments):
        terms.append(cp.sum_squares(Wdd[rows] @ cx - kappa * (Wd[rows] @ cx - v[j])))
        terms.append(cp.sum_squares(Wdd[rows] @ cy - kp * (W[rows] @ cy - y[j]) - kv * (Wd[rows] @ cy)))
    eq = [W[0] @ cx == b[0], Wd[0] @ cx == b[1], Wdd[0] @ cx == b[2],
          W[0] @ cy == b[3], Wd[0] @ cy == b[4], Wdd[0] @ cy == b[5]]
    if cfg.terminal_lateral_velocity:
        eq.append(Wd[-1] @ cy == b[6])
    problem = cp.Problem(cp.Minimize(cp.sum(terms)), eq)

    def cost(cx_, cy_, v_, y_):
        total = w * np.sum((Wdd @ cx_) ** 2) + w * np.sum((Wdd @ cy_) ** 2)
        for j, rows in enumerate(segments):
            total += np.sum((Wdd[rows] @ cx_ - kappa * (Wd[rows] @ cx_ - v_[j])) ** 2)
            total += np.sum((Wdd[rows] @ cy_ - kp * (W[rows] @ cy_ - y_[j]) - kv * (Wd[rows] @ cy_)) ** 2)
        return float(total)

    return _Problem(problem, cx, cy, v, y, b, cost)


def qp_cost(xi, p, basis_config: BasisConfig = BasisConfig(),
            behaviour_config: BehaviourConfig = BehaviourConfig()) -> float:
    """The QP cost above for xi (22,) and p (8,) [v1..v4 m/s, y1..y4 m] (float64)."""
    prob = _build(basis_config, behaviour_config)
    xi, p = np.asarray(xi, np.float64), np.asarray(p, np.float64)
    n1, m = basis_config.degree + 1, behaviour_config.num_segments
    return prob.cost(xi[:n1], xi[n1:], p[:m], p[m:])


def solve_qp_independent(p, ego, *, basis_config: BasisConfig = BasisConfig(),
                         behaviour_config: BehaviourConfig = BehaviourConfig()) -> IndependentQPResult:
    """Solve the QP of the module docstring for p (8,) and ego (4,) [vx, vy, ax, ay] with
    Clarabel. Never raises on solver failure (see ``status``)."""
    prob = _build(basis_config, behaviour_config)
    p = np.asarray(p, np.float64).reshape(-1)
    vx, vy, ax, ay = np.asarray(ego, np.float64).reshape(4)
    m = behaviour_config.num_segments
    prob.v.value, prob.y.value = p[:m], p[m:]
    rhs = [0.0, vx, ax, 0.0, vy, ay] + ([0.0] if behaviour_config.terminal_lateral_velocity else [])
    prob.b.value = np.array(rhs)
    start = time.perf_counter()
    try:
        prob.problem.solve(solver=cp.CLARABEL, **CLARABEL_OPTIONS)
    except cp.error.SolverError as exc:
        return IndependentQPResult(None, float("nan"), f"solver_error: {exc}", time.perf_counter() - start)
    wall = time.perf_counter() - start
    status = str(prob.problem.status)
    if prob.cx.value is None:
        return IndependentQPResult(None, float("nan"), status, wall)
    xi = np.concatenate([prob.cx.value, prob.cy.value]).astype(np.float64)
    stats = prob.problem.solver_stats
    solve_time = float(stats.solve_time) if stats.solve_time is not None else wall
    return IndependentQPResult(xi, prob.cost(prob.cx.value, prob.cy.value, p[:m], p[m:]), status, solve_time)
