"""The polish step: its interior-point QP against Clarabel, and ``projection.polish.polish``
against the KKT conditions of the projection problem (verify.kkt)."""

import cvxpy as cp
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffproj.config import ProjectionConfig
from diffproj.projection import POLISH_STARTS, ProjectionSolver, SolveStatus
from diffproj.projection.ipm import cholesky_solve, solve_inequality_qp
from diffproj.projection.polish import first_subproblem, polish, run_polished
from diffproj.qp import BehaviouralQP
from diffproj.scene import make_scene
from diffproj.tolerances import tolerances_for
from verify.kkt import projection_constraints, projection_kkt_residual

TOL64 = tolerances_for("float64")
# KKT stationarity (relative, verify.kkt) that a polished answer must reach; the ADMM answers
# converged to c_res <= 1e-3 reach a median of 0.016 and a max of 0.55 (tests/test_reference.py).
POLISHED_KKT_STATIONARITY = 1e-4


def _random_qp(rng, r, m, shift):
    A = rng.normal(size=(r, r))
    H = A @ A.T / r + np.eye(r)
    return H, rng.normal(size=r) * 3, rng.normal(size=(m, r)), rng.uniform(0.1, 2.0, m) - shift


def _clarabel(H, g, G, h, penalty):
    r, m = G.shape[1], G.shape[0]
    z, t = cp.Variable(r), cp.Variable(m)
    prob = cp.Problem(cp.Minimize(0.5 * cp.quad_form(z, H) + g @ z + penalty * cp.sum(t)), [G @ z <= h + t, t >= 0])
    prob.solve(solver="CLARABEL")
    return z.value, t.value


def test_cholesky_solve_matches_numpy(x64):
    rng = np.random.default_rng(0)
    A = rng.normal(size=(9, 9))
    M, b = A @ A.T + 0.1 * np.eye(9), rng.normal(size=9)
    got = np.asarray(cholesky_solve(jnp.asarray(M), jnp.asarray(b)))
    np.testing.assert_allclose(got, np.linalg.solve(M, b), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("shift", [0.0, 3.0], ids=["feasible", "elastic"])
def test_interior_point_qp_matches_clarabel(x64, shift):
    """Feasible QPs are solved exactly (t = 0); infeasible ones at their exact-penalty optimum."""
    rng = np.random.default_rng(1)
    solve = jax.jit(lambda H, g, G, h: solve_inequality_qp(H, g, G, h, jnp.zeros(H.shape[0]), penalty=50.0,
                                                           iterations=40))
    for _ in range(3):
        H, g, G, h = _random_qp(rng, 6, 60, shift)
        z_ref, t_ref = _clarabel(H, g, G, h, 50.0)
        sol = solve(*map(jnp.asarray, (H, g, G, h)))
        assert np.max(np.abs(np.asarray(sol.z) - z_ref)) <= 1e-6 * max(1.0, np.max(np.abs(z_ref)))
        assert abs(float(jnp.sum(sol.elastic)) - float(np.sum(t_ref))) <= 1e-6 * max(1.0, float(np.sum(t_ref)))
        if shift == 0.0:
            assert float(jnp.sum(sol.elastic)) <= 1e-8
        assert float(jnp.min(sol.multiplier)) >= 0.0


DRIVING_SCENE = "drive-2l-d3-s1000-k30"  # docs/figures/random_scenes.json: a two-lane queue at 3.6 m/s


def _total(H, g, G, h, z, penalty):
    z = np.asarray(z, np.float64)
    return 0.5 * z @ H @ z + g @ z + penalty * np.sum(np.maximum(G @ z - h, 0.0))


@pytest.fixture(scope="module")
def driving_subproblems():
    """The polish's first subproblem (``first_subproblem``) of two samples of a driving scene,
    at the anchor (the anchors drive into the queue) and at the answer of ``run_polished``
    (300 ADMM iterations and the polish), float64."""
    from reference.scoring import drawn_behaviours
    from diffproj.scene_json import load_scenes

    spec = [s for s in load_scenes("docs/figures/random_scenes.json", strict=False).specs if s.name == DRIVING_SCENE][0]
    with jax.enable_x64(True):
        scene = spec.scene.astype(jnp.float64)
        solver = ProjectionSolver(ProjectionConfig().updated(iterations=300))
        p = drawn_behaviours(spec, 4, 0)[1:3]
        xs = jax.vmap(lambda pp: BehaviouralQP().solve(pp, jnp.asarray(scene.ego)))(jnp.asarray(p, jnp.float64))
        polished = jax.jit(jax.vmap(lambda x: run_polished(solver, x, scene)[0].xi))(xs)
        build = jax.jit(lambda x, at: first_subproblem(solver, x, scene, at))
        out = []
        for i in range(xs.shape[0]):
            for label, at in (("anchor", xs[i]), ("polished", polished[i])):
                out.append((f"{i}-{label}", tuple(np.asarray(a) for a in build(xs[i], at))))
        return out


@pytest.mark.parametrize("penalty", [1e6, 1e9])
def test_interior_point_qp_solves_the_polish_subproblems_in_40_steps(x64, driving_subproblems, penalty):
    """At the exact-penalty prices the polishes use (1e6; 1e9 in diffproj.multistart), 40 steps
    reach Clarabel's optimum of the elastic subproblem at the anchors and at the polished
    answers of a dense driving scene, to 1e-6 relative (the totals reach 6e10 at 1e9, where Clarabel's
    own accuracy is about 1e-7 relative: measured 1.8e-7). Starting at t = violation + 1 on every row
    missed it at the polished answers at 1e9 (by 0.1 %), and t = 1 / mu_t everywhere by
    18-27 % at the anchors (docs/convergence.md, "The polish's subproblems")."""
    solve = jax.jit(lambda H, g, G, h, z: solve_inequality_qp(H, g, G, h, z, penalty=penalty, iterations=40))
    for label, (H, g, G, h, z0) in driving_subproblems:
        sol = solve(*map(jnp.asarray, (H, g, G, h, z0)))
        z_ref, _ = _clarabel(H, g, G, h, penalty)
        got, want = _total(H, g, G, h, sol.z, penalty), _total(H, g, G, h, z_ref, penalty)
        assert got <= want + 1e-6 * max(1.0, abs(want)), (label, got, want)


SCENES = [
    make_scene(lanes=(-7.0, 7.0), ego=(12.0, 0.0, 0.0, 0.0), obstacles=[(25.0, 0.0, 8.0, 0.0)]),
    make_scene(lanes=(-7.0, 7.0), ego=(10.0, 0.0, 0.0, 0.0),
               obstacles=[(20.0, 0.0, 9.0, 0.0), (30.0, 3.5, 11.0, 0.0)]),
    make_scene(lanes=(-7.0, 7.0), ego=(10.0, 0.0, 0.0, 0.0),
               obstacles=[(18.0, 4.0, 11.0, 0.0), (-12.5, 0.0, 10.8, 0.0), (35.0, -3.5, 9.0, 0.0)]),
]


@pytest.fixture(scope="module")
def polished_cases():
    """Per scene 3 anchors: the ADMM answer after 300 iterations and its polish (float64)."""
    with jax.enable_x64(True):
        cfg = ProjectionConfig().updated(iterations=300)
        solver = ProjectionSolver(cfg)
        rng = np.random.default_rng(4)
        run = jax.jit(jax.vmap(lambda x, s: solver.run(x, s).xi, in_axes=(0, None)))
        polish_all = jax.jit(jax.vmap(lambda x, sc, a: polish(solver, x, sc, a), in_axes=(0, None, 0)))
        cases = []
        for scene in SCENES:
            p = np.concatenate([rng.uniform(8.0, 22.0, (3, 4)), rng.uniform(-4.0, 4.0, (3, 4))], axis=1)
            xs = jax.vmap(lambda pp: BehaviouralQP().solve(pp, jnp.asarray(scene.ego)))(jnp.asarray(p))
            admm = run(xs, scene)
            out = polish_all(xs, scene, admm)
            for i in range(3):
                cases.append(dict(scene=scene, cfg=cfg, xi_star=np.asarray(xs[i]), admm=np.asarray(admm[i]),
                                  xi=np.asarray(out.xi[i]), residual=float(out.residual.total[i]),
                                  objective=float(out.objective[i]), polished=bool(out.polished[i])))
        return cases


def _objective(xi, xi_star):
    return 0.5 * float(np.sum((np.asarray(xi) - np.asarray(xi_star)) ** 2))


def test_polish_never_returns_a_worse_point(polished_cases):
    for c in polished_cases:
        res_in = float(ProjectionSolver(c["cfg"]).residuals(jnp.asarray(c["admm"]), c["scene"]).total)
        if res_in <= TOL64.projection_residual:
            assert c["residual"] <= TOL64.projection_residual
            assert c["objective"] <= _objective(c["admm"], c["xi_star"]) * (1 + 1e-12)
        else:
            assert c["residual"] <= res_in
        assert c["objective"] == pytest.approx(_objective(c["xi"], c["xi_star"]), rel=1e-12)


def test_polished_answers_are_feasible_kkt_points(polished_cases):
    """Every polished answer is feasible and meets KKT stationarity with right-signed
    multipliers, far below the level the ADMM answers reach."""
    assert all(c["polished"] for c in polished_cases)
    for c in polished_cases:
        assert c["residual"] <= TOL64.projection_residual
        assert projection_constraints(c["xi"], c["scene"], c["cfg"]).max_violation <= 1e-6
        kkt = projection_kkt_residual(c["xi"], c["xi_star"], c["scene"], c["cfg"], active_tol=1e-6)
        assert kkt["stationarity"] <= POLISHED_KKT_STATIONARITY, kkt
        assert kkt["dual"] <= POLISHED_KKT_STATIONARITY, kkt


def test_polish_lowers_the_objective_of_converged_admm_answers(polished_cases):
    gains = [_objective(c["admm"], c["xi_star"]) - c["objective"] for c in polished_cases]
    assert min(gains) >= 0.0
    assert max(gains) > 0.0  # it does something: the ADMM answers are not yet optimal


def test_solve_with_polish_reports_converged(x64):
    scene = SCENES[0]
    solver = ProjectionSolver(ProjectionConfig().updated(iterations=200))
    xs = BehaviouralQP().solve(jnp.asarray([14.0] * 4 + [0.0] * 4), jnp.asarray(scene.ego))
    out = jax.jit(lambda x: solver.solve(x, scene, max_iterations=200, polish=True))(xs)
    assert int(out.status) == int(SolveStatus.CONVERGED)
    assert bool(out.polished)
    assert float(out.residual.total) <= TOL64.projection_residual
    plain = solver.solve(xs, scene, max_iterations=200)
    assert not bool(plain.polished)
    assert _objective(out.xi, xs) <= _objective(plain.xi, xs) * (1 + 1e-12)


def test_polish_keeps_float32_and_stays_finite():
    scene = SCENES[1]
    solver = ProjectionSolver(ProjectionConfig().updated(iterations=100))
    xs = BehaviouralQP().solve(jnp.asarray([14.0] * 4 + [0.0] * 4, jnp.float32), jnp.asarray(scene.ego, jnp.float32))
    admm = solver.run(xs, scene).xi
    out = jax.jit(lambda x, xi: polish(solver, x, scene, xi, steps=4))(xs, admm)
    assert out.xi.dtype == jnp.float32
    assert bool(jnp.all(jnp.isfinite(out.xi)))
    # the rule "never worse than the input" holds in float32 too
    assert float(out.residual.total) <= float(solver.residuals(admm, scene).total) + 1e-6


def _several_starts_return_the_best_single_start_answer(cases, transform=lambda f: f):
    """xi (m, 2n): each start is polished as on its own, and the best by ``best_start``
    (feasibility tier, then objective) is returned with its index. ``transform`` wraps the
    polish (``jax.jit``: one compilation for every case, as the scenes share their shapes)."""
    solver = ProjectionSolver(cases[0]["cfg"])
    polished = transform(lambda x, sc, s: polish(solver, x, sc, s, steps=6))
    for c in cases:
        xs, scene = jnp.asarray(c["xi_star"]), c["scene"]
        starts = jnp.stack([jnp.asarray(c["admm"]), xs, jnp.asarray(c["admm"]) * 0.9 + xs * 0.1])
        multi = polished(xs, scene, starts)
        singles = [polished(xs, scene, s) for s in starts]
        tiers = [0 if float(o.residual.total) <= 1e-3 * TOL64.projection_residual else
                 1 if float(o.residual.total) <= TOL64.projection_residual else 2 for o in singles]
        best = min(tiers)
        candidates = [i for i, t in enumerate(tiers) if t == best]
        value = (lambda o: float(o.objective)) if best < 2 else (lambda o: float(o.residual.total))
        # starts that end at the same point tie up to rounding (vmapped and single polishes
        # round differently): any start within 1e-8 of the best value is a right answer
        low = min(value(singles[i]) for i in candidates)
        right = [i for i in candidates if value(singles[i]) <= low + 1e-8 * max(1.0, abs(low))]
        want = int(multi.start)
        assert want in right, (want, right, [value(o) for o in singles], tiers)
        # vmapped and single polishes round differently (measured: 1.9e-10 on coefficients ~ 200)
        np.testing.assert_allclose(np.asarray(multi.xi), np.asarray(singles[want].xi), rtol=1e-8, atol=1e-8)
        assert float(multi.objective) == pytest.approx(float(singles[want].objective), rel=1e-8)


def test_polish_from_several_starts_returns_the_best_single_start_answer_under_jit(x64, polished_cases):
    """One case of every scene, the polish compiled once; the slow sibling calls it eagerly."""
    _several_starts_return_the_best_single_start_answer(polished_cases[::3], jax.jit)


@pytest.mark.slow
def test_polish_from_several_starts_returns_the_best_single_start_answer(x64, polished_cases):
    _several_starts_return_the_best_single_start_answer(polished_cases[::3])


def test_polish_rejects_starts_of_the_wrong_rank(x64):
    solver = ProjectionSolver(ProjectionConfig().updated(iterations=10))
    xs = BehaviouralQP().solve(jnp.asarray([14.0] * 4 + [0.0] * 4), jnp.asarray(SCENES[0].ego))
    with pytest.raises(ValueError, match=r"shape \(2n,\) or \(m, 2n\)"):
        polish(solver, xs, SCENES[0], jnp.zeros((1, 2) + xs.shape))


@pytest.mark.parametrize("name, reaches_reference", [
    (("2-lane-sparse-05", 1), False),
    pytest.param(("4-lane-medium-06", 3), True, marks=pytest.mark.slow),  # the same path, and Ipopt's optimum
], ids=["infeasible-basin", "worse-minimum"])
def test_run_polished_leaves_the_final_iterates_basin_when_an_earlier_start_is_better(x64, name, reaches_reference):
    """Built-in suite samples where polishing only the final ADMM iterate (1000 iterations)
    ends infeasible (c_res 4.7) or in a local minimum 17 % above Ipopt's; an early iterate
    of the same run (POLISH_STARTS) leads to a feasible KKT point, on the second one to
    Ipopt's optimum (on the first, compare's latest multi-start reference is 8 % lower)."""
    from reference.suite_scores import load_stored

    suite = load_stored()
    i = suite.names.index(name)
    scene = suite.specs[suite.scene_index[i]].scene
    solver = ProjectionSolver(ProjectionConfig().updated(iterations=1000))
    xs = BehaviouralQP().solve(jnp.asarray(suite.behaviour[i]), jnp.asarray(scene.ego))
    out, admm = jax.jit(lambda x: run_polished(solver, x, scene))(xs)
    final_only = jax.jit(lambda x, a: polish(solver, x, scene, a))(xs, admm.xi)
    assert float(out.residual.total) <= TOL64.projection_residual
    assert int(out.start) < len(POLISH_STARTS) - 1
    assert (float(final_only.residual.total) > TOL64.projection_residual
            or float(final_only.objective) >= 1.1 * float(out.objective))
    if reaches_reference:
        assert float(out.objective) <= 1.001 * suite.reference[i]
