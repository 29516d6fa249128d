"""The non-convex projection NLP in CasADi, solved by Ipopt (MUMPS): a local reference.

    minimize   1/2 ||xi - xi*||^2                                  xi = [c_x, c_y] (22,)
    subject to A xi - b = 0                                         (me rows)
               1 - (x - x_o,i)^2 / a^2 - (y - y_o,i)^2 / b^2 <= 0   per obstacle i, sample t
               xd^2 + yd^2 - v_max^2 <= 0                           per sample
               v_min^2 - xd^2 - yd^2 <= 0                           per sample, only if v_min > 0
               xdd^2 + ydd^2 - a_max^2 <= 0                         per sample
               y - upper <= 0,  lower - y <= 0                      per sample

The NLP's variables are xi and the sampled x, y, xd, yd, xdd, ydd (tied to xi by the
linear "link" rows x = W c_x, ...): the same feasible set and optimum as in xi alone, but
each constraint reads one or two variables, so Ipopt's linear systems stay sparse (3-4x
faster per iteration than the dense form, measured on dense suite scenes).

The ellipse rows are Table I's expression verbatim. The speed/acceleration bounds are
written squared (same feasible set as Table I's ||.|| <= bound, but smooth at zero
velocity, where the norm's gradient is undefined); their multipliers therefore belong to
the squared form (mu_squared = mu_norm / (2 ||v||) at an active bound).

The basis, the boundary rows and the obstacle motion are ``verify.judge``'s (written from
their definitions), never diffproj's: a bug there cannot hide in the reference.

One NLP is built per (number of active obstacles, configs, solver options) and cached;
xi*, b, the sampled obstacle centres and the lane bounds are NLP parameters, so repeated
solves reuse the same CasADi function and Ipopt instance. A solve never raises: failures
(infeasible, time limit, evaluation errors) come back as ``success=False`` with Ipopt's
status string.
"""

from __future__ import annotations

import functools
import os
import time
from typing import NamedTuple

# MUMPS (inside Ipopt) runs OpenMP threads; on these small systems they only contend, most of
# all on a busy machine: one thread halved the CPU time per Ipopt iteration (13-20 ms to 6-9 ms,
# lifted NLP, 3-obstacle suite scene, 2 shared cores). Set before the OpenMP runtime loads with
# the solver; an explicit OMP_NUM_THREADS is kept.
os.environ.setdefault("OMP_NUM_THREADS", "1")

import casadi as ca  # noqa: E402
import numpy as np

from diffproj.config import BasisConfig, BehaviourConfig, ProjectionConfig

from verify import tolerances_reference as _tol
from verify.judge import basis as judge_basis
from verify.judge import equality_matrix, equality_rhs, obstacle_centres

DEFAULT_MAX_WALL_TIME_S = _tol.IPOPT_MAX_WALL_TIME_S
# Ipopt termination: its defaults (tol 1e-8 on the scaled KKT error) except a larger
# iteration cap; the wall-time cap is what bounds a solve.
IPOPT_OPTIONS = {"tol": 1e-8, "constr_viol_tol": 1e-8, "max_iter": _tol.IPOPT_MAX_ITER}


class IpoptResult(NamedTuple):
    """One Ipopt solve.

    xi: (22,) final iterate (also on failure); lam_g: (m,) constraint multipliers in the
    row order of ``layout`` (>= 0 for the <= 0 rows at a solution); objective:
    1/2||xi - xi*||^2 in m^2; status: Ipopt's return_status; success: Ipopt reported success;
    iterations: Ipopt iterations; wall_time_s: wall time of the call in s;
    max_violation: largest constraint violation of xi (equality |.|, inequalities max(g, 0));
    layout: {"equality" | "link" | "obstacle" | "speed_max" | "speed_min" | "acceleration" |
    "lane_upper" | "lane_lower": slice into lam_g}; "equality" and "link" are equality rows.
    """

    xi: np.ndarray
    lam_g: np.ndarray
    objective: float
    status: str
    success: bool
    iterations: int
    wall_time_s: float
    max_violation: float
    layout: dict


class _NLP(NamedTuple):
    solver: ca.Function
    lbg: np.ndarray
    ubg: np.ndarray
    layout: dict
    num_params: int
    basis: object


def _layout(me: int, num: int, k: int, with_vmin: bool) -> dict:
    sizes = [("equality", me), ("link", 6 * num), ("obstacle", k * num), ("speed_max", num)]
    if with_vmin:
        sizes.append(("speed_min", num))
    sizes += [("acceleration", num), ("lane_upper", num), ("lane_lower", num)]
    out, start = {}, 0
    for name, size in sizes:
        out[name] = slice(start, start + size)
        start += size
    return out


@functools.lru_cache(maxsize=32)
def _build(num_obstacles: int, basis_config: BasisConfig, behaviour_config: BehaviourConfig,
           ellipse_a: float, ellipse_b: float, v_min: float, v_max: float, a_max: float,
           max_wall_time_s: float, warm_multipliers: bool, options: tuple) -> _NLP:
    basis = judge_basis(basis_config)  # the basis from its formula, not diffproj's
    A_np = equality_matrix(basis_config, behaviour_config)
    n, num, me, k = basis.num_coefficients, basis.t.size, A_np.shape[0], num_obstacles
    W, Wd, Wdd, A = (ca.DM(np.array(m)) for m in (basis.W, basis.Wd, basis.Wdd, A_np))

    # decision variables: xi (2n), then the sampled x, y, xd, yd, xdd, ydd (num each),
    # tied to xi by linear rows; every constraint then reads one or two variables, which
    # keeps Ipopt's linear systems sparse (3-4x faster per iteration than the dense form)
    xi = ca.SX.sym("xi", 2 * n)
    x, y, xd, yd, xdd, ydd = (ca.SX.sym(name, num) for name in ("x", "y", "xd", "yd", "xdd", "ydd"))
    z = ca.vertcat(xi, x, y, xd, yd, xdd, ydd)
    xi_star = ca.SX.sym("xi_star", 2 * n)
    b = ca.SX.sym("b", me)
    obs_x = ca.SX.sym("obs_x", num, k)  # column i: centre of obstacle i over time
    obs_y = ca.SX.sym("obs_y", num, k)
    lower = ca.SX.sym("lower")
    upper = ca.SX.sym("upper")
    params = ca.vertcat(xi_star, b, ca.vec(obs_x), ca.vec(obs_y), lower, upper)

    cx, cy = xi[:n], xi[n:]
    rows = [ca.mtimes(A, xi) - b,
            x - ca.mtimes(W, cx), y - ca.mtimes(W, cy), xd - ca.mtimes(Wd, cx), yd - ca.mtimes(Wd, cy),
            xdd - ca.mtimes(Wdd, cx), ydd - ca.mtimes(Wdd, cy)]
    for i in range(k):  # Table I: -(x - x_o)^2/a^2 - (y - y_o)^2/b^2 + 1 <= 0
        rows.append(-((x - obs_x[:, i]) ** 2) / ellipse_a**2
                    - ((y - obs_y[:, i]) ** 2) / ellipse_b**2 + 1.0)
    speed_sq = xd**2 + yd**2
    rows.append(speed_sq - v_max**2)
    if v_min > 0:
        rows.append(v_min**2 - speed_sq)
    rows += [xdd**2 + ydd**2 - a_max**2, y - upper, lower - y]
    g = ca.vertcat(*rows)
    f = 0.5 * ca.sumsqr(xi - xi_star)

    layout = _layout(me, num, k, v_min > 0)
    m = g.shape[0]
    lbg = np.full(m, -np.inf)
    ubg = np.zeros(m)
    lbg[: layout["link"].stop] = 0.0  # boundary rows and links are equalities

    ipopt = {"print_level": 0, "sb": "yes", "linear_solver": "mumps",
             "max_wall_time": float(max_wall_time_s)}
    ipopt.update(IPOPT_OPTIONS)
    ipopt.update(dict(options))
    if warm_multipliers:
        ipopt.update({"warm_start_init_point": "yes", "mu_init": 1e-6,
                      "warm_start_bound_push": 1e-9, "warm_start_mult_bound_push": 1e-9})
    solver = ca.nlpsol("projection_nlp", "ipopt", {"x": z, "p": params, "f": f, "g": g},
                       {"ipopt": ipopt, "print_time": False, "error_on_fail": False})
    return _NLP(solver, lbg, ubg, layout, int(params.shape[0]), basis)


def _lift(xi: np.ndarray, basis) -> np.ndarray:
    """The NLP's variables for coefficients xi (2n,): xi and its sampled values."""
    n = basis.num_coefficients
    cx, cy = xi[:n], xi[n:]
    return np.concatenate([xi, basis.W @ cx, basis.W @ cy, basis.Wd @ cx, basis.Wd @ cy,
                           basis.Wdd @ cx, basis.Wdd @ cy])


def _violation(g: np.ndarray, layout: dict) -> float:
    eq = slice(0, layout["link"].stop)
    ineq = np.delete(g, np.arange(eq.start, eq.stop))
    v_eq = float(np.max(np.abs(g[eq]))) if eq.stop > eq.start else 0.0
    v_in = float(np.max(np.maximum(ineq, 0.0))) if ineq.size else 0.0
    return max(v_eq, v_in)


#: Ipopt return statuses -> the verdicts reference.compare counts apart
_VERDICTS = {"Maximum_WallTime_Exceeded": "time_limit", "Maximum_CpuTime_Exceeded": "time_limit",
             "Maximum_Iterations_Exceeded": "iteration_limit", "Infeasible_Problem_Detected": "infeasible"}
VERDICTS = ("solved", "time_limit", "iteration_limit", "infeasible", "error")


def ipopt_verdict(result: "IpoptResult") -> str:
    """One of VERDICTS: "solved" (Ipopt reported success), "time_limit" (wall clock),
    "iteration_limit" (max_iter), "infeasible" (Ipopt's local infeasibility verdict) or
    "error" (anything else: restoration failure, evaluation errors, ...)."""
    if result.success:
        return "solved"
    return _VERDICTS.get(result.status, "error")


def solve_projection_ipopt(xi_star, scene, config: ProjectionConfig = ProjectionConfig(), *,
                           xi0=None, lam_g0=None,
                           max_wall_time_s: float = DEFAULT_MAX_WALL_TIME_S,
                           basis_config: BasisConfig = BasisConfig(),
                           behaviour_config: BehaviourConfig = BehaviourConfig(),
                           options: dict | None = None) -> IpoptResult:
    """Locally optimal projection of xi* (22,) in ``scene`` (obstacles with mask == 1,
    constant-velocity prediction, lane bounds, ego state) under ``config``'s limits.

    Cold start from xi* when xi0 is None, else warm start from xi0 (22,) (e.g. the JAX
    answer). lam_g0 (m,) additionally warm-starts the multipliers (Ipopt's
    warm_start_init_point, with a small initial barrier). ``options``: extra Ipopt
    options (a new combination builds a new NLP). Never raises on solver failure.
    """
    if not float(max_wall_time_s) > 0 or not np.isfinite(max_wall_time_s):
        raise ValueError(f"max_wall_time_s must be a finite number > 0, got {max_wall_time_s}")
    basis = judge_basis(basis_config)
    ox, oy = obstacle_centres(scene, basis.t)
    k = ox.shape[0]
    nlp = _build(k, basis_config, behaviour_config, float(config.problem.ellipse_a), float(config.problem.ellipse_b),
                 float(config.problem.v_min), float(config.problem.v_max), float(config.problem.a_max),
                 float(max_wall_time_s), lam_g0 is not None,
                 tuple(sorted((options or {}).items())))
    xi_star = np.asarray(xi_star, dtype=np.float64).reshape(-1)
    lanes = np.asarray(scene.lanes, dtype=np.float64)
    # ox (k, num) flattened row by row = CasADi's column-major vec() of the (num, k) symbol
    params = np.concatenate([xi_star, equality_rhs(scene.ego, behaviour_config),
                             ox.reshape(-1), oy.reshape(-1), lanes[:1], lanes[1:]])
    x0 = xi_star if xi0 is None else np.asarray(xi0, dtype=np.float64).reshape(-1)
    args = {"x0": _lift(x0, nlp.basis), "p": params, "lbg": nlp.lbg, "ubg": nlp.ubg}
    if lam_g0 is not None:
        args["lam_g0"] = np.asarray(lam_g0, dtype=np.float64).reshape(-1)
    start = time.perf_counter()
    try:
        sol = nlp.solver(**args)
    except RuntimeError as exc:  # evaluation failure that CasADi turns into an exception
        m = nlp.lbg.shape[0]
        return IpoptResult(x0.copy(), np.full(m, np.nan), float("nan"), f"exception: {exc}",
                           False, 0, time.perf_counter() - start, float("nan"), nlp.layout)
    wall = time.perf_counter() - start
    stats = nlp.solver.stats()
    xi = np.array(sol["x"], dtype=np.float64).reshape(-1)[: x0.size]
    g = np.array(sol["g"], dtype=np.float64).reshape(-1)
    return IpoptResult(
        xi=xi,
        lam_g=np.array(sol["lam_g"], dtype=np.float64).reshape(-1),
        objective=0.5 * float(np.sum((xi - xi_star) ** 2)),
        status=str(stats.get("return_status", "unknown")),
        success=bool(stats.get("success", False)),
        iterations=int(stats.get("iter_count", 0)),
        wall_time_s=wall,
        max_violation=_violation(g, nlp.layout),
        layout=dict(nlp.layout),
    )
