"""The JAX QP and projection against independent reference solvers (reference/, verify/).

Unmarked tests are fast smoke/hand-checked tests of the reference and KKT code. Tests
marked ``verification`` compare the JAX solvers with OSQP, Clarabel and the independent
multi-start Ipopt references on random inputs, judged by verify.judge:
``pytest -m verification tests/test_reference.py`` (6.5 min on the 2 shared cores under a
load of about 8, 18 min 40 s under a load of about 10; most of it the 20 multi-start
references).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from diffproj.basis import make_basis
from diffproj.config import BasisConfig, ProjectionConfig
from diffproj.projection import ProjectionSolver, project_batch
from diffproj.projection.polish import polish
from diffproj.qp import BehaviouralQP, equality_rhs, qp_matrices
from diffproj.scene import make_scene
from diffproj.tolerances import tolerances_for
from verify.common import equality_rhs_np
from reference.ipopt import solve_projection_ipopt
from reference.multistart import nonconvex_reference
from reference.scoring import within_ratio
from reference.qp import qp_problem, solve_qp_reference
from reference.socp import solve_projection_socp
from verify import tolerances_reference as tol
from verify.judge import judge
from verify.kkt import projection_constraints, projection_kkt_residual, qp_kkt_residual

TOL64 = tolerances_for("float64")
TOL32 = tolerances_for("float32")
CFG = ProjectionConfig()
BASIS = make_basis(BasisConfig())

# JAX iterations for the obstacle-free comparison. Max violation (verify.judge) over the 15
# anchors below at 3000 iterations: 1.0e-4, a factor 10 under tol.PROJECTION_VIOLATION (an
# earlier build of the loop measured 100 it 0.55, 500 it 9.0e-3, 1000 it 1.8e-3, 1500 it
# 3.2e-4, 2000 it 5.1e-5, 3000 it 9.8e-6).
OBSTACLE_FREE_ITERATIONS = 3000
# JAX iterations for the non-convex comparison (most samples reach c_res < 1e-2 by then).
NONCONVEX_ITERATIONS = 1000
IPOPT_WALL_TIME_S = 5.0
# The unmarked Ipopt checks below are decided by Ipopt's iteration limit; their wall clock is
# only a guard against a hung solve (5 s was exceeded on the 2 shared cores under a load of 10).
GUARD_WALL_TIME_S = 120.0

# The ADMM iterations alone, measured here at 1000 iterations against the independent
# references (judged by verify.judge): 18 of 20 converged, 17 within 5 %, warm-start move
# <= 1e-2 on 17 of 18 converged answers (test_nonconvex_levels_reached). Criteria that stay
# clearly unmet are strict xfails, so an XPASS fails and the marker must go.
NOT_CONVERGED = pytest.mark.xfail(
    strict=True, raises=AssertionError,
    reason="the ADMM iterations alone have not met this criterion at the documented iterations "
           "(levels reached: the *_levels_reached / near_kkt tests; with the polish the criteria "
           "are met: test_polished_answers_meet_the_nonconvex_criteria, "
           "test_obstacle_free_polished_answers_match_socp)")


@pytest.fixture(scope="module")
def x64_module():
    """float64 in JAX for the module-scoped reference data below (restored afterwards).
    Single tests use the function-scoped ``x64`` fixture of conftest.py."""
    with jax.enable_x64(True):
        yield


@functools.partial(jax.jit, static_argnums=(0, 3))
def _project(solver, xi_star, scene, iterations):
    return project_batch(solver, xi_star, scene, iterations=iterations).xi


@functools.partial(jax.jit, static_argnums=(0,))
def _polish(solver, xi_star, scene, xi):
    """compare's default solver after the ADMM iterations: ``diffproj.projection.polish.polish``."""
    return jax.vmap(lambda x, sc, a: polish(solver, x, sc, a), in_axes=(0, None, 0))(xi_star, scene, xi).xi


def _rel(a, ref):
    """max |a - ref| / max(1, max |ref|)."""
    a, ref = np.asarray(a, np.float64), np.asarray(ref, np.float64)
    return float(np.max(np.abs(a - ref)) / max(1.0, float(np.max(np.abs(ref)))))


def _qp_inputs(rng, count):
    """count random (p (8,), ego (4,)) pairs: speeds as the network's sigmoid*40 + 0.3."""
    out = []
    for _ in range(count):
        p = np.concatenate([rng.uniform(0.3, 40.3, 4), rng.uniform(-8.0, 8.0, 4)])
        ego = np.array([rng.uniform(0.0, 30.0), rng.uniform(-2.0, 2.0),
                        rng.uniform(-4.0, 4.0), rng.uniform(-2.0, 2.0)])
        out.append((p, ego))
    return out


def _anchors(scene, P):
    """QP outputs xi* (B, 22) float64 for behavioural inputs P (B, 8) in a scene."""
    return np.asarray(BehaviouralQP().solve(jnp.asarray(P, jnp.float64),
                                            jnp.asarray(scene.ego, jnp.float64)))


def _objective(xi, xi_star):
    return 0.5 * float(np.sum((np.asarray(xi) - np.asarray(xi_star)) ** 2))


# ====================================================================== fast tests
def test_qp_one_input_matches_clarabel(x64):
    p = np.array([12.0, 14.0, 16.0, 18.0, 0.0, 1.5, 3.5, 3.5])
    ego = np.array([10.0, 0.3, 0.5, -0.2])
    qp = BehaviouralQP()
    xi = np.asarray(qp.solve(jnp.asarray(p), jnp.asarray(ego)))
    nu = np.asarray(qp.multipliers(jnp.asarray(p), jnp.asarray(ego)))
    ref = solve_qp_reference(p, ego, "CLARABEL")
    assert ref.success, ref.status
    assert _rel(xi, ref.xi) <= TOL64.qp_solution
    assert _rel(nu, ref.nu) <= TOL64.qp_solution
    assert qp_problem() is qp_problem()  # built once, reused
    np.testing.assert_array_equal(equality_rhs_np(ego), np.asarray(equality_rhs(jnp.asarray(ego))))
    with pytest.raises(ValueError, match="solver"):
        solve_qp_reference(p, ego, "GUROBI")


def test_socp_small_against_ipopt(x64):
    """Two independent references agree on an obstacle-free projection that is active."""
    scene = make_scene(lanes=(-7.0, 7.0), ego=(12.0, 0.0, 0.0, 0.0))
    xi_star = _anchors(scene, np.array([[20.0, 38.0, 6.0, 38.0, -3.4, -1.4, 5.9, -1.6]]))[0]
    socp = solve_projection_socp(xi_star, scene, CFG)
    ipopt = solve_projection_ipopt(xi_star, scene, CFG, max_wall_time_s=GUARD_WALL_TIME_S)
    assert socp.success and ipopt.success, (socp.status, ipopt.status)
    assert projection_constraints(xi_star, scene, CFG).max_violation > 1.0  # really projects
    assert projection_constraints(socp.xi, scene, CFG).max_violation <= tol.IPOPT_VIOLATION
    assert _rel(ipopt.xi, socp.xi) <= tol.REFERENCE_CROSS_AGREEMENT
    assert abs(ipopt.objective - socp.objective) <= 1e-5 * max(1.0, socp.objective)


def test_socp_feasible_anchor_is_returned_and_vmin_rejected(x64):
    scene = make_scene(lanes=(-7.0, 7.0), ego=(15.0, 0.0, 0.0, 0.0))
    xi_star = _anchors(scene, np.array([[15.0] * 4 + [0.0] * 4]))[0]
    res = solve_projection_socp(xi_star, scene, CFG)
    assert res.success
    assert res.objective <= 1e-12
    with pytest.raises(ValueError, match="v_min"):
        solve_projection_socp(xi_star, scene, CFG.updated(v_min=0.1))


def test_ipopt_solve_returns_a_kkt_point(x64):
    scene = make_scene(lanes=(-7.0, 7.0), ego=(12.0, 0.0, 0.0, 0.0), obstacles=[(25.0, 0.0, 8.0, 0.0)])
    xi_star = _anchors(scene, np.array([[14.0, 14.0, 14.0, 14.0, 0.0, 0.0, 0.0, 0.0]]))[0]
    assert projection_constraints(xi_star, scene, CFG).obstacle.max() > 0  # anchor collides
    res = solve_projection_ipopt(xi_star, scene, CFG, max_wall_time_s=GUARD_WALL_TIME_S)
    assert res.success, res.status
    assert res.max_violation <= tol.IPOPT_VIOLATION
    assert res.lam_g.shape == (sum(s.stop - s.start for s in res.layout.values()),)
    equalities = np.arange(res.layout["link"].stop)  # boundary rows, then the sampled-value links
    assert res.layout["equality"].stop == res.layout["link"].start == 7
    assert np.all(np.delete(res.lam_g, equalities) >= -1e-8)
    kkt = projection_kkt_residual(res.xi, xi_star, scene, CFG)
    assert kkt["stationarity"] <= tol.IPOPT_KKT_STATIONARITY
    assert kkt["complementarity"] <= tol.IPOPT_KKT_COMPLEMENTARITY
    assert kkt["num_active"] >= 1


def test_ipopt_infeasible_scene_reports_failure_without_raising(x64):
    # A parked car 2 m ahead: x(0) = y(0) = 0 is fixed by A xi = b and lies inside its
    # ellipse (g = 1 - 2^2/6^2 > 0 at t = 0), so no trajectory is feasible.
    scene = make_scene(lanes=(-7.0, 7.0), ego=(12.0, 0.0, 0.0, 0.0), obstacles=[(2.0, 0.0, 0.0, 0.0)])
    xi_star = _anchors(scene, np.array([[12.0] * 4 + [0.0] * 4]))[0]
    res = solve_projection_ipopt(xi_star, scene, CFG, max_wall_time_s=GUARD_WALL_TIME_S)
    assert not res.success
    assert isinstance(res.status, str) and "Infeasible" in res.status
    assert res.max_violation >= 1 - 2.0**2 / 6.0**2 - 1e-6
    assert res.xi.shape == (22,)
    # A wall-time limit is also a failure, reported the same way.
    timed = solve_projection_ipopt(xi_star, scene, CFG, max_wall_time_s=1e-4)
    assert not timed.success and "WallTime" in timed.status


def test_qp_kkt_residual_hand_checkable(x64):
    mats = qp_matrices()
    p = np.array([10.0, 10.0, 10.0, 10.0, 0.0, 0.0, 0.0, 0.0])
    ego = np.array([10.0, 0.0, 0.0, 0.0])
    xi = np.asarray(BehaviouralQP().solve(jnp.asarray(p), jnp.asarray(ego)))
    nu = np.asarray(BehaviouralQP().multipliers(jnp.asarray(p), jnp.asarray(ego)))
    exact = qp_kkt_residual(xi, nu, p, ego)
    assert exact["stationarity"] <= TOL64.qp_kkt and exact["primal"] <= TOL64.qp_kkt
    # Perturb one multiplier by d: the gradient changes by exactly d A^T e_j.
    d, j = 0.5, 1
    scale = np.linalg.norm(mats.Q, 2) * np.linalg.norm(xi) + np.linalg.norm(mats.L @ p)
    nu_bad = nu.copy()
    nu_bad[j] += d
    got = qp_kkt_residual(xi, nu_bad, p, ego)["stationarity"]
    assert got == pytest.approx(d * np.linalg.norm(mats.A[j]) / scale, rel=1e-6)
    # Shift x by 1 m: only x(0) = 0 breaks, by 1, and ||b|| = 10.
    xi_bad = xi.copy()
    xi_bad[:11] += 1.0  # Bernstein basis sums to one: x(t) + 1
    assert qp_kkt_residual(xi_bad, nu, p, ego)["primal"] == pytest.approx(0.1, rel=1e-12)


def _straight_line(v, y0):
    """xi of x(t) = v t, y(t) = y0 (Bernstein coefficients of a line / a constant)."""
    n = BASIS.num_coefficients
    cx = v * BASIS.horizon * np.arange(n) / (n - 1)
    return np.concatenate([cx, np.full(n, y0)])


def test_projection_constraints_hand_checkable():
    v, y0 = 10.0, 1.0
    scene = make_scene(lanes=(-2.0, 3.0), ego=(v, 0.0, 0.0, 0.0), obstacles=[(50.0, 2.0, 0.0, 0.0)])
    cfg = CFG.updated(v_min=4.0)
    cv = projection_constraints(_straight_line(v, y0), scene, cfg)
    t = BASIS.t
    np.testing.assert_allclose(cv.obstacle[0], 1 - (v * t - 50.0) ** 2 / 36.0 - 1.0 / 3.2**2, atol=1e-9)
    np.testing.assert_allclose(cv.speed_max, v - 30.0, atol=1e-9)
    np.testing.assert_allclose(cv.speed_min, 4.0 - v, atol=1e-9)
    np.testing.assert_allclose(cv.acceleration, -8.0, atol=1e-9)
    np.testing.assert_allclose(cv.lane_upper, y0 - 3.0, atol=1e-12)
    np.testing.assert_allclose(cv.lane_lower, -2.0 - y0, atol=1e-12)
    # At t = 5 s the ego is at x = 50 m inside the ellipse: 1 - (1/3.2)^2 > 0.
    assert cv.max_violation == pytest.approx(1 - 1 / 3.2**2, abs=1e-3)
    # Jacobians against central differences at a generic point.
    xi = np.random.default_rng(5).normal(size=22) * 20.0
    g, J, labels = projection_constraints(xi, scene, cfg).stacked()
    assert J.shape == (len(labels), 22) and len(g) == 6 * 100
    h = 1e-6
    fd = np.stack([(projection_constraints(xi + h * e, scene, cfg).stacked()[0]
                    - projection_constraints(xi - h * e, scene, cfg).stacked()[0]) / (2 * h)
                   for e in np.eye(22)], axis=1)
    np.testing.assert_allclose(J, fd, atol=1e-6 * np.abs(J).max())


def test_projection_kkt_residual_hand_checkable():
    n = BASIS.num_coefficients
    scene = make_scene(lanes=(-7.0, 7.0), ego=(10.0, 0.0, 0.0, 0.0))
    xi = _straight_line(10.0, 0.0)  # feasible, nothing active (speed 10, accel 0, y 0)
    A = qp_matrices().A
    # xi = xi*: nothing to explain.
    k = projection_kkt_residual(xi, xi, scene, CFG)
    assert k["stationarity"] == 0 and k["primal"] <= 1e-12 and k["num_active"] == 0
    # xi* = xi + A^T w: the gradient -A^T w is absorbed by nu alone, nu = w.
    w = np.arange(1.0, 8.0)
    k = projection_kkt_residual(xi, xi + A.T @ w, scene, CFG)
    assert k["stationarity"] <= 1e-12
    np.testing.assert_allclose(k["nu"], w, rtol=1e-9)
    # A gradient in the null space of A with no active row cannot be explained: exactly 1.
    z = scipy.linalg.null_space(A)[:, 0] * 3.0
    assert projection_kkt_residual(xi, xi - z, scene, CFG)["stationarity"] == pytest.approx(1.0)
    # y(t) = upper everywhere: every lane_upper row is active with J row [0, W_t].
    xi_up = _straight_line(10.0, 7.0)
    J_up = np.concatenate([np.zeros_like(BASIS.W), BASIS.W], axis=1)
    push = np.zeros(100)
    push[40:60] = 0.1  # mu >= 0 on 20 rows
    good = projection_kkt_residual(xi_up, xi_up + J_up.T @ push, scene, CFG)
    assert good["stationarity"] <= 1e-9 and good["dual"] <= 1e-9 and good["num_active"] == 100
    # The opposite gradient needs mu <= 0: not a minimum; the sign explains the residual.
    bad = projection_kkt_residual(xi_up, xi_up - J_up.T @ push, scene, CFG)
    assert bad["stationarity"] > 0.1
    assert bad["dual"] == pytest.approx(bad["stationarity"], rel=1e-6)
    assert xi_up[n] == 7.0  # y(0) = 7: the equality defect shows in primal
    assert bad["primal"] == pytest.approx(7.0 / np.linalg.norm(equality_rhs_np(scene.ego)), rel=1e-9)


# ====================================================================== verification: QP
@pytest.fixture(scope="module")
def qp_cases(x64_module):
    """20 random inputs with the JAX float64/float32 answers and both references."""
    qp = BehaviouralQP()
    cases = []
    for p, ego in _qp_inputs(np.random.default_rng(2024), 20):
        xi64 = np.asarray(qp.solve(jnp.asarray(p), jnp.asarray(ego)))
        nu64 = np.asarray(qp.multipliers(jnp.asarray(p), jnp.asarray(ego)))
        p32, ego32 = jnp.asarray(p, jnp.float32), jnp.asarray(ego, jnp.float32)
        xi32 = np.asarray(qp.solve(p32, ego32))
        nu32 = np.asarray(qp.multipliers(p32, ego32))
        assert xi32.dtype == np.float32
        cases.append(dict(p=p, ego=ego, xi64=xi64, nu64=nu64, xi32=xi32, nu32=nu32,
                          osqp=solve_qp_reference(p, ego, "OSQP"),
                          clarabel=solve_qp_reference(p, ego, "CLARABEL")))
    return cases


@pytest.mark.verification
def test_qp_float64_matches_osqp_and_clarabel(qp_cases):
    for c in qp_cases:
        assert c["osqp"].success and c["clarabel"].success, (c["osqp"].status, c["clarabel"].status)
    d_osqp = [_rel(c["xi64"], c["osqp"].xi) for c in qp_cases]
    d_clar = [_rel(c["xi64"], c["clarabel"].xi) for c in qp_cases]
    d_refs = [_rel(c["osqp"].xi, c["clarabel"].xi) for c in qp_cases]
    d_nu = [_rel(c["nu64"], c["clarabel"].nu) for c in qp_cases]
    assert max(d_osqp) <= TOL64.qp_solution, d_osqp
    assert max(d_clar) <= TOL64.qp_solution, d_clar
    assert max(d_refs) <= TOL64.qp_solution, d_refs
    assert max(d_nu) <= TOL64.qp_solution, d_nu


@pytest.mark.verification
def test_qp_float32_within_float32_tolerance(qp_cases):
    d = [_rel(c["xi32"], c["clarabel"].xi) for c in qp_cases]
    assert max(d) <= TOL32.qp_solution, d


@pytest.mark.verification
def test_qp_jax_kkt_residual_is_tiny(qp_cases):
    for c in qp_cases:
        k64 = qp_kkt_residual(c["xi64"], c["nu64"], c["p"], c["ego"])
        k32 = qp_kkt_residual(c["xi32"], c["nu32"], c["p"], c["ego"])
        assert max(k64.values()) <= TOL64.qp_kkt, k64
        assert max(k32.values()) <= TOL32.qp_kkt, k32


# ====================================================================== obstacle-free projection
OBSTACLE_FREE_SCENES = [
    make_scene(lanes=(-7.0, 7.0), ego=(12.0, 0.0, 0.0, 0.0)),
    make_scene(lanes=(-3.0, 7.0), ego=(25.0, 0.5, 0.0, 0.0)),
    make_scene(lanes=(-5.0, 5.0), ego=(29.0, 0.0, 1.0, 0.0)),
]


def _draw_and_project(scene, rng, speeds, offsets, iterations):
    """Five anchors from behaviours drawn in the given ranges, and their JAX projections."""
    P = np.stack([np.concatenate([rng.uniform(*speeds, 4), rng.uniform(*offsets, 4)]) for _ in range(5)])
    xs = _anchors(scene, P)
    return xs, np.asarray(_project(ProjectionSolver(CFG), jnp.asarray(xs), scene, iterations))


@pytest.fixture(scope="module")
def obstacle_free_cases(x64_module):
    """Per scene: anchors (high speeds and out-of-lane offsets), SOCP optima, JAX answers."""
    rng = np.random.default_rng(11)
    cases = []
    for scene in OBSTACLE_FREE_SCENES:
        xs, xj = _draw_and_project(scene, rng, (0.3, 40.3), (-9.0, 9.0), OBSTACLE_FREE_ITERATIONS)
        # compare's default: 1000 ADMM iterations, then the polish
        admm = _project(ProjectionSolver(CFG), jnp.asarray(xs), scene, NONCONVEX_ITERATIONS)
        xp = np.asarray(_polish(ProjectionSolver(CFG), jnp.asarray(xs), scene, admm))
        for x, j, q in zip(xs, xj, xp):
            cases.append(dict(scene=scene, xi_star=x, jax=j, polished=q, socp=solve_projection_socp(x, scene, CFG)))
    return cases


@pytest.mark.verification
def test_obstacle_free_jax_projection_is_feasible(obstacle_free_cases):
    """The ADMM alone at OBSTACLE_FREE_ITERATIONS: feasible to PROJECTION_VIOLATION (measured max
    1.0e-4 over the 15 anchors, a factor 10 of margin) and not below the certified optimum by
    more than that violation allows (measured min gap -1.7e-5 relative, a factor 60)."""
    for c in obstacle_free_cases:
        assert c["socp"].success, c["socp"].status
    viol = [projection_constraints(c["jax"], c["scene"], CFG).max_violation for c in obstacle_free_cases]
    assert max(viol) <= tol.PROJECTION_VIOLATION, viol
    # The SOCP optimum is a lower bound of every feasible point's objective; an answer that
    # violates a bound by up to PROJECTION_VIOLATION may lie below it, by as much as the
    # objective gap allowed for it (SOCP_OBJECTIVE_GAP, relative to max(1, optimum)).
    gaps = [(_objective(c["jax"], c["xi_star"]) - c["socp"].objective) / max(1.0, c["socp"].objective)
            for c in obstacle_free_cases]
    print("obstacle-free, ADMM alone: max violation", max(viol), "gaps", np.round(gaps, 7).tolist())
    assert min(gaps) >= -tol.SOCP_OBJECTIVE_GAP, gaps


@pytest.mark.verification
def test_obstacle_free_polished_answers_match_socp(obstacle_free_cases):
    """1000 ADMM iterations plus the polish: feasible and at the SOCP optimum on every case
    (the criterion the ADMM iterations alone miss, above)."""
    viol = [projection_constraints(c["polished"], c["scene"], CFG).max_violation for c in obstacle_free_cases]
    assert max(viol) <= tol.PROJECTION_VIOLATION, viol
    gaps = [(_objective(c["polished"], c["xi_star"]) - c["socp"].objective) / max(1.0, c["socp"].objective)
            for c in obstacle_free_cases]
    assert max(np.abs(gaps)) <= tol.SOCP_OBJECTIVE_GAP, np.round(gaps, 6).tolist()


@pytest.mark.verification
def test_obstacle_free_ipopt_agrees_with_socp(obstacle_free_cases):
    for c in obstacle_free_cases[::3]:
        res = solve_projection_ipopt(c["xi_star"], c["scene"], CFG, max_wall_time_s=IPOPT_WALL_TIME_S)
        assert res.success, res.status
        assert _rel(res.xi, c["socp"].xi) <= tol.REFERENCE_CROSS_AGREEMENT


@pytest.mark.verification
def test_obstacle_free_jax_objective_matches_socp(obstacle_free_cases):
    gaps = [(_objective(c["jax"], c["xi_star"]) - c["socp"].objective) / max(1.0, c["socp"].objective)
            for c in obstacle_free_cases]
    assert max(np.abs(gaps)) <= tol.SOCP_OBJECTIVE_GAP, np.round(gaps, 4).tolist()


# ====================================================================== non-convex projection
NONCONVEX_SCENES = [
    make_scene(lanes=(-7.0, 7.0), ego=(12.0, 0.0, 0.0, 0.0), obstacles=[(25.0, 0.0, 8.0, 0.0)]),
    make_scene(lanes=(-7.0, 7.0), ego=(10.0, 0.0, 0.0, 0.0),
               obstacles=[(20.0, 0.0, 9.0, 0.0), (30.0, 3.5, 11.0, 0.0)]),
    make_scene(lanes=(-7.0, 7.0), ego=(10.0, 0.0, 0.0, 0.0),
               obstacles=[(18.0, 4.0, 11.0, 0.0), (-15.0, 0.0, 12.0, 0.0), (40.0, -3.5, 9.0, 0.0)]),
    make_scene(lanes=(-7.0, 7.0), ego=(10.0, 0.0, 0.0, 0.0),
               obstacles=[(18.0, 4.0, 11.0, 0.0), (-12.5, 0.0, 10.8, 0.0), (35.0, -3.5, 9.0, 0.0),
                          (50.0, 0.0, 10.0, 0.0)]),
]


@pytest.fixture(scope="module")
def nonconvex_cases(x64_module):
    """Per scene 5 anchors: the JAX answer (ADMM alone) and its polish, the independent
    reference (multi-start Ipopt from the problem alone, reference/multistart.py) and Ipopt
    warm-started at each answer (the local-optimality check, never the reference)."""
    rng = np.random.default_rng(3)
    cases = []
    for scene in NONCONVEX_SCENES:
        xs, xj = _draw_and_project(scene, rng, (5.0, 25.0), (-6.0, 6.0), NONCONVEX_ITERATIONS)
        xp = np.asarray(_polish(ProjectionSolver(CFG), jnp.asarray(xs), scene, jnp.asarray(xj)))
        for x, j, q in zip(xs, xj, xp):
            cases.append(dict(
                scene=scene, xi_star=x, jax=j, polished=q,
                reference=nonconvex_reference(x, scene, CFG, max_wall_time_s=IPOPT_WALL_TIME_S),
                warm=solve_projection_ipopt(x, scene, CFG, xi0=j, max_wall_time_s=IPOPT_WALL_TIME_S),
                warm_polished=solve_projection_ipopt(x, scene, CFG, xi0=q, max_wall_time_s=IPOPT_WALL_TIME_S)))
    return cases


@pytest.mark.verification
def test_nonconvex_ipopt_references_are_kkt_points(nonconvex_cases):
    """Every case has an independent reference, and it is a KKT point by verify.kkt."""
    missing = [i for i, c in enumerate(nonconvex_cases) if not c["reference"].solved]
    assert not missing, [nonconvex_cases[i]["reference"].attempts for i in missing]
    for c in nonconvex_cases:
        ref = c["reference"]
        assert judge(ref.xi, c["scene"], CFG).violation <= tol.REFERENCE_VIOLATION
        kkt = projection_kkt_residual(ref.xi, c["xi_star"], c["scene"], CFG)
        assert kkt["stationarity"] <= tol.IPOPT_KKT_STATIONARITY, kkt
        assert kkt["complementarity"] <= tol.IPOPT_KKT_COMPLEMENTARITY, kkt


# The answers judged: "jax" (ADMM iterations only) or "polished" (then the polish, compare's
# default), each with its Ipopt warm start.
ADMM, POLISHED = ("jax", "warm"), ("polished", "warm_polished")


def _converged(c, which=ADMM):
    """Feasible by the independent judge (float64 bounds), not by the solver's residual."""
    return judge(c[which[0]], c["scene"], CFG).feasible


def _headline(cases, which=ADMM):
    """compare's criterion as a count: converged and within 5 % of the reference."""
    return sum(_converged(c, which) and within_ratio(_objective(c[which[0]], c["xi_star"]), c["reference"].objective)
               for c in cases)


def _warm_moves(cases, which=ADMM):
    """(moved <= 1e-2, judged): converged answers whose warm start Ipopt solved."""
    conv = [c for c in cases if _converged(c, which) and c[which[1]].success]
    return sum(_rel(c[which[1]].xi, c[which[0]]) <= tol.IPOPT_WARM_START_MOVE for c in conv), len(conv)


# Levels of the ADMM alone (1000 iterations, float64) on these 20 cases, as counts, measured
# on the 2-core AMD EPYC VM (no AVX-512) against the independent references: converged 18,
# headline (converged and within 5 %) 17, warm start moves <= 1e-2 on 17 of the 18 converged
# answers. Floors sit MARGIN = 2 samples below: the ADMM's last bits differ between CPUs, and
# with them single samples (the same cases, judged by the solver's residual against the
# earlier cold/warm reference, gave 17 of 18 warm moves on an AVX-512 machine and 18 of 18
# here). The goals (18 of 20 within 5 %; 95 % of the warm moves, 18 of 18) are one sample
# away, inside that rounding, so they are not kept as strict xfails (either would pass or fail
# by one sample): the floors are the tests, and the goals are met by the polished answers
# (test_polished_answers_meet_the_nonconvex_criteria).
CONVERGED_LEVEL, HEADLINE_LEVEL, WARM_MOVE_LEVEL = 18, 17, 17
MARGIN = 2


@pytest.mark.verification
def test_nonconvex_levels_reached(nonconvex_cases):
    """Floors at the level the ADMM alone reaches (a regression breaks them)."""
    conv = sum(_converged(c) for c in nonconvex_cases)
    head = _headline(nonconvex_cases)
    moved, judged = _warm_moves(nonconvex_cases)
    print(f"ADMM alone: converged {conv} of {len(nonconvex_cases)}, headline {head}, warm move ok {moved} of {judged}")
    assert conv >= CONVERGED_LEVEL - MARGIN
    assert head >= HEADLINE_LEVEL - MARGIN
    assert moved >= WARM_MOVE_LEVEL - MARGIN


# KKT of converged JAX answers (verify.kkt, multipliers estimated by NNLS over the rows
# within active_tol of active): stationarity relative to max(1, ||xi - xi*||). The goal is
# CONVERGED_KKT_STATIONARITY on every converged answer. Measured (1000 iterations, the 18
# answers the judge finds feasible): median 0.015, max 0.32 (32x the goal: the strict xfail
# below sits clearly on its failing side); the dual-sign part <= 0.014. Feasibility is
# reached before the duals settle, so the level reached is asserted below.
CONVERGED_KKT_STATIONARITY = 1e-2
CONVERGED_KKT_MEDIAN_LEVEL = 0.02
CONVERGED_KKT_MAX_LEVEL = 0.6


def _converged_kkt(cases, which=ADMM, active_tol=1e-2):
    conv = [c for c in cases if _converged(c, which)]
    assert conv
    out = [projection_kkt_residual(c[which[0]], c["xi_star"], c["scene"], CFG, active_tol=active_tol) for c in conv]
    return np.array([k["stationarity"] for k in out]), np.array([k["dual"] for k in out])


@pytest.mark.verification
def test_polished_answers_meet_the_nonconvex_criteria(nonconvex_cases):
    """compare's default solver (1000 ADMM iterations, then the polish) on these cases:
    every criterion at its goal: converged share and headline >= IPOPT_PASS_FRACTION, the
    warm start moves <= 1e-2 on >= IPOPT_WARM_START_FRACTION of the converged answers, and
    every converged answer is a KKT point (stationarity <= CONVERGED_KKT_STATIONARITY with
    right-signed multipliers, active set taken at 1e-6)."""
    n = len(nonconvex_cases)
    conv = sum(_converged(c, POLISHED) for c in nonconvex_cases)
    head = _headline(nonconvex_cases, POLISHED)
    moved, judged = _warm_moves(nonconvex_cases, POLISHED)
    stat, dual = _converged_kkt(nonconvex_cases, POLISHED, active_tol=1e-6)
    print(f"polished: converged {conv} of {n}, headline {head}, warm move ok {moved} of {judged}, "
          f"KKT stationarity max {stat.max():.1e}")
    assert conv >= tol.IPOPT_PASS_FRACTION * n
    assert head >= tol.IPOPT_PASS_FRACTION * n
    assert judged > 0 and moved >= tol.IPOPT_WARM_START_FRACTION * judged
    assert np.max(stat) <= CONVERGED_KKT_STATIONARITY, stat
    assert np.max(dual) <= CONVERGED_KKT_STATIONARITY, dual


@pytest.mark.verification
def test_converged_jax_answers_are_near_kkt_points(nonconvex_cases):
    stat, dual = _converged_kkt(nonconvex_cases)
    print("KKT stationarity of converged JAX answers:", np.round(np.sort(stat), 4).tolist())
    assert np.median(stat) <= CONVERGED_KKT_MEDIAN_LEVEL
    assert np.max(stat) <= CONVERGED_KKT_MAX_LEVEL
    assert np.max(dual) <= CONVERGED_KKT_MEDIAN_LEVEL  # stationary with right-signed multipliers


@pytest.mark.verification
@NOT_CONVERGED
def test_converged_jax_answers_are_kkt_points(nonconvex_cases):
    stat, _ = _converged_kkt(nonconvex_cases)
    assert np.max(stat) <= CONVERGED_KKT_STATIONARITY, stat
