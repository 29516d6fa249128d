"""The independent reference of a projection problem: Ipopt from starts built from the
problem alone (reference/starts.py), the best accepted solve kept.

An Ipopt solve is *accepted* when Ipopt reports success **and** the independent judge
(verify/judge.py) finds its answer feasible to REFERENCE_VIOLATION / REFERENCE_EQUALITY:
Ipopt's own word is not enough. When no start is accepted, the starts that failed are
solved again with other settings (RETRY_OPTIONS: Ipopt's adaptive barrier update and a
longer wall clock); if none is accepted then either, the problem has *no reference*. That
is reported apart and never counted against the solver under test.

Obstacle-free problems (v_min = 0) have a certified reference instead: the Clarabel SOCP
(reference/socp.py) at tight tolerances, retried at Clarabel's default tolerances with more
iterations, then Ipopt from xi* (convex problem: its local optimum is the global one), each
accepted only when optimal and judged feasible.

The problems of one scene differ only in their anchor, so they share one feasible set: a
second pass (``sibling_reference``) starts Ipopt, for each problem, from the references
found for the other problems of its scene (feasible points of its own constraint set), and
keeps the best accepted solve of both passes.

Nothing here looks at the answer of the solver under test; the warm start at that answer
is compare's local-optimality check, not part of the reference.
"""

from __future__ import annotations

import time
from typing import Any, NamedTuple

import numpy as np

from diffproj.config import BasisConfig, BehaviourConfig, ProjectionConfig

from verify import tolerances_reference as TOL
from verify.judge import constraint_values

from .ipopt import ipopt_verdict, solve_projection_ipopt
from .starts import problem_starts

#: settings of the second attempt when no start was accepted (Ipopt's defaults otherwise)
RETRY_OPTIONS = {"mu_strategy": "adaptive"}
RETRY_WALL_TIME_FACTOR = 3.0


class Reference(NamedTuple):
    """The reference of one problem.

    status: "solved" or "no_reference"; xi (2n,) the best accepted answer (None without);
    objective 1/2 ||xi - xi*||^2 (NaN without); source: label of the start it came from
    ("socp", "socp-retry", "ipopt" for obstacle-free problems); attempts: one dict per
    solve (label, verdict, objective, iterations, time_s, violation, accepted, retry);
    time_s: wall time of all solves.
    """

    status: str
    xi: np.ndarray | None
    objective: float
    source: str | None
    attempts: list
    time_s: float

    @property
    def solved(self) -> bool:
        return self.status == "solved"

    def record(self) -> dict[str, Any]:
        """JSON-ready summary (without xi)."""
        return {"status": self.status, "objective": self.objective, "source": self.source,
                "accepted": sum(a["accepted"] for a in self.attempts), "solves": len(self.attempts),
                "time_s": self.time_s, "attempts": self.attempts}


def accept(xi, scene, config, basis_config=BasisConfig(), behaviour_config=BehaviourConfig()) -> tuple[bool, float]:
    """(accepted, violation): the judge's check of a reference answer (float64 bounds of a
    converged exact solver: REFERENCE_VIOLATION and REFERENCE_EQUALITY)."""
    if xi is None or not np.all(np.isfinite(xi)):
        return False, float("inf")
    cv = constraint_values(xi, scene, config, basis_config=basis_config, behaviour_config=behaviour_config)
    viol = max(cv.max_violation, 0.0)
    return bool(viol <= TOL.REFERENCE_VIOLATION and cv.equality_defect <= TOL.REFERENCE_EQUALITY), \
        float(max(viol, cv.equality_defect))


def _attempt(label, res, verdict, accepted, violation, retry):
    return {"label": label, "verdict": verdict, "objective": float(res.objective), "iterations": int(res.iterations),
            "time_s": float(res.wall_time_s), "violation": violation, "accepted": accepted, "retry": retry}


def nonconvex_reference(xi_star, scene, config: ProjectionConfig = ProjectionConfig(), *,
                        max_wall_time_s: float = TOL.IPOPT_MAX_WALL_TIME_S, max_iter: int = TOL.IPOPT_MAX_ITER,
                        basis_config: BasisConfig = BasisConfig(),
                        behaviour_config: BehaviourConfig = BehaviourConfig()) -> Reference:
    """Multi-start Ipopt reference of the projection of xi* (2n,) in ``scene``."""
    xi_star = np.asarray(xi_star, np.float64).reshape(-1)
    start_time = time.perf_counter()
    starts = problem_starts(xi_star, scene, config, basis_config=basis_config, behaviour_config=behaviour_config)
    attempts, best = [], None

    def run(label, xi0, wall, options, retry):
        nonlocal best
        res, ok = _judged_ipopt(xi_star, scene, config, label, xi0, wall, options, retry, attempts,
                                basis_config, behaviour_config)
        if ok and (best is None or res.objective < best[1]):
            best = (res.xi, float(res.objective), label)

    options = {"max_iter": int(max_iter)}
    for s in starts:
        run(s.label, s.xi, max_wall_time_s, options, False)
    if best is None:
        retry = dict(options, **RETRY_OPTIONS)
        for s in starts:
            run(s.label, s.xi, RETRY_WALL_TIME_FACTOR * max_wall_time_s, retry, True)
    elapsed = time.perf_counter() - start_time
    if best is None:
        return Reference("no_reference", None, float("nan"), None, attempts, elapsed)
    return Reference("solved", best[0], best[1], best[2], attempts, elapsed)


def _judged_ipopt(xi_star, scene, config, label, xi0, wall, options, retry, attempts, basis_config,
                  behaviour_config):
    """One Ipopt solve from ``xi0``, judged (``accept``) and appended to ``attempts``; returns
    (result, accepted)."""
    res = solve_projection_ipopt(xi_star, scene, config, xi0=xi0, max_wall_time_s=wall, options=options,
                                 basis_config=basis_config, behaviour_config=behaviour_config)
    verdict = ipopt_verdict(res)
    ok, viol = accept(res.xi, scene, config, basis_config, behaviour_config) if res.success else (False, float("nan"))
    if res.success and not ok:
        verdict = "inaccurate"
    attempts.append(_attempt(label, res, verdict, ok, viol, retry))
    return res, ok


def obstacle_free_reference(xi_star, scene, config: ProjectionConfig = ProjectionConfig(), *,
                            max_wall_time_s: float = TOL.IPOPT_MAX_WALL_TIME_S, max_iter: int = TOL.IPOPT_MAX_ITER,
                            basis_config: BasisConfig = BasisConfig(),
                            behaviour_config: BehaviourConfig = BehaviourConfig()) -> Reference:
    """Certified reference of an obstacle-free projection (v_min = 0): Clarabel SOCP, its
    retry, then Ipopt; the first accepted answer."""
    from .socp import CLARABEL_SOCP_OPTIONS, solve_projection_socp

    xi_star = np.asarray(xi_star, np.float64).reshape(-1)
    start_time = time.perf_counter()
    attempts = []
    for label, opts in (("socp", None), ("socp-retry", {"tol_gap_abs": 1e-8, "tol_gap_rel": 1e-8, "tol_feas": 1e-8,
                                                        "max_iter": 4 * CLARABEL_SOCP_OPTIONS["max_iter"]})):
        soc = solve_projection_socp(xi_star, scene, config, basis_config=basis_config,
                                    behaviour_config=behaviour_config, options=opts)
        ok, viol = accept(soc.xi, scene, config, basis_config, behaviour_config) if soc.success \
            else (False, float("nan"))
        attempts.append({"label": label, "verdict": soc.status if ok or not soc.success else "inaccurate",
                         "objective": float(soc.objective), "iterations": int(soc.iterations),
                         "time_s": float(soc.solve_time_s), "violation": viol, "accepted": ok, "retry": label != "socp"})
        if ok:
            return Reference("solved", soc.xi, float(soc.objective), label, attempts, time.perf_counter() - start_time)
    res = solve_projection_ipopt(xi_star, scene, config, max_wall_time_s=max_wall_time_s,
                                 options={"max_iter": int(max_iter)}, basis_config=basis_config,
                                 behaviour_config=behaviour_config)
    ok, viol = accept(res.xi, scene, config, basis_config, behaviour_config) if res.success else (False, float("nan"))
    attempts.append(_attempt("ipopt", res, ipopt_verdict(res) if ok or not res.success else "inaccurate", ok, viol,
                             True))
    elapsed = time.perf_counter() - start_time
    if ok:
        return Reference("solved", res.xi, float(res.objective), "ipopt", attempts, elapsed)
    return Reference("no_reference", None, float("nan"), None, attempts, elapsed)


def sibling_reference(xi_star, scene, config: ProjectionConfig, base: Reference, siblings: list, *,
                      max_wall_time_s: float = TOL.IPOPT_MAX_WALL_TIME_S, max_iter: int = TOL.IPOPT_MAX_ITER,
                      basis_config: BasisConfig = BasisConfig(),
                      behaviour_config: BehaviourConfig = BehaviourConfig()) -> Reference:
    """``base`` improved by Ipopt started from ``siblings``: [(label, xi)] the references of the
    other problems of the same scene. They differ only in the anchor, so their constraint
    set is this one and each sibling reference is a feasible start (judged so), whatever the
    start plans of reference/starts.py could reach. Returns the best accepted of ``base``
    and these solves (their attempts appended, with retry False)."""
    xi_star = np.asarray(xi_star, np.float64).reshape(-1)
    start_time = time.perf_counter()
    attempts = list(base.attempts)
    best = (base.xi, base.objective, base.source) if base.solved else None
    for label, xi0 in siblings:
        res, ok = _judged_ipopt(xi_star, scene, config, label, np.asarray(xi0, np.float64), max_wall_time_s,
                                {"max_iter": int(max_iter)}, False, attempts, basis_config, behaviour_config)
        if ok and (best is None or res.objective < best[1]):
            best = (res.xi, float(res.objective), label)
    elapsed = base.time_s + time.perf_counter() - start_time
    if best is None:
        return Reference("no_reference", None, float("nan"), None, attempts, elapsed)
    return Reference("solved", best[0], best[1], best[2], attempts, elapsed)
