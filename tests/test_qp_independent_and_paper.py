"""The independent QP reference (built from the cost's definition) and the paper's
fixed-point iteration plug-in."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from diffproj.basis import make_basis
from diffproj.config import BehaviourConfig, ProjectionConfig
from diffproj.qp import BehaviouralQP
from diffproj.scene import make_scene
from reference.paper import paper_projection
from reference.qp import solve_qp_reference
from reference.qp_independent import bernstein_from_formula, qp_cost, solve_qp_independent
from reference.solvers import SOLVERS, residual_of, resolve_solver
from verify import tolerances_reference as tol

P = np.array([12.0, 14.0, 16.0, 18.0, 0.0, 1.5, 3.5, 3.5])
EGO = np.array([10.0, 0.3, 0.5, -0.2])


def _rel(a, b):
    return float(np.max(np.abs(a - b)) / max(1.0, float(np.max(np.abs(b)))))


def test_formula_basis_matches_the_project_basis():
    basis = make_basis()
    for mine, theirs in zip(bernstein_from_formula(10, 15.0, basis.t), (basis.W, basis.Wd, basis.Wdd)):
        np.testing.assert_allclose(mine, theirs, atol=1e-11)


def test_independent_qp_agrees_with_the_jax_qp(x64):
    for p, ego in [(P, EGO), (np.array([0.3, 40.0, 5.0, 20.0, -8.0, 8.0, 0.0, 2.0]), np.array([25.0, -1.0, 3.0, 1.0]))]:
        ref = solve_qp_independent(p, ego)
        assert ref.success, ref.status
        xi = np.asarray(BehaviouralQP().solve(jnp.asarray(p), jnp.asarray(ego)))
        assert _rel(xi, ref.xi) <= tol.QP_INDEPENDENT_AGREEMENT
        assert qp_cost(xi, p) == pytest.approx(ref.objective, rel=1e-9)


@pytest.mark.parametrize("change", [{"lateral_position_gain": 21.0}, {"speed_gain": 19.0},
                                    {"smoothness_weight": 1.2}, {"lateral_velocity_gain": 8.0}])
def test_a_wrong_cost_is_caught_only_by_the_independent_reference(x64, change):
    """A JAX QP with a wrong gain: the shared-matrix references (built from the same wrong
    qp_matrices) agree with it, the independent one does not."""
    wrong = BehaviourConfig().replace(**change)
    xi = np.asarray(BehaviouralQP(behaviour_config=wrong).solve(jnp.asarray(P), jnp.asarray(EGO)))
    shared = solve_qp_reference(P, EGO, "CLARABEL", behaviour_config=wrong)
    assert _rel(xi, shared.xi) <= 1e-7  # the second line cannot see it
    independent = solve_qp_independent(P, EGO)
    assert _rel(xi, independent.xi) > 100 * tol.QP_INDEPENDENT_AGREEMENT
    assert qp_cost(xi, P) > independent.objective * (1 + 1e-9)


def test_paper_iteration_reduces_the_residual_and_keeps_feasible_anchors(x64):
    scene = make_scene(lanes=(-3.0, 7.0), ego=(10.0, 0.0, 0.0, 0.0),
                       obstacles=[(25.0, 0.0, 8.0, 0.0), (-20.0, 4.0, 11.0, 0.0)])
    cfg = ProjectionConfig()
    p = np.array([[14.0] * 4 + [0.0] * 4, [10.0] * 4 + [4.0] * 4])
    xi_star = np.asarray(BehaviouralQP().solve(jnp.asarray(p), jnp.asarray(scene.ego)))
    before = residual_of(xi_star, scene, cfg)
    xi = paper_projection(xi_star, scene, 200, cfg)
    after = residual_of(xi, scene, cfg)
    assert np.all(np.isfinite(xi)) and np.all(after < before), (before, after)
    # equality constraints hold exactly (the xi step is an equality-constrained solve)
    from diffproj.qp import qp_matrices
    from verify.common import equality_rhs_np

    np.testing.assert_allclose(xi @ qp_matrices().A.T, np.broadcast_to(equality_rhs_np(scene.ego), (2, 7)),
                               atol=1e-8)
    # a feasible anchor is a fixed point (the paper's known property)
    free = make_scene(lanes=(-7.0, 7.0), ego=(10.0, 0.0, 0.0, 0.0))
    anchor = np.asarray(BehaviouralQP().solve(jnp.asarray(p[:1]), jnp.asarray(free.ego)))
    assert residual_of(anchor, free, cfg)[0] == 0.0
    np.testing.assert_allclose(paper_projection(anchor, free, 50, cfg), anchor, atol=1e-9)
    # the ego on an obstacle centre: the algebraic angle update stays finite
    on = make_scene(lanes=(-7.0, 7.0), ego=(10.0, 0.0, 0.0, 0.0), obstacles=[(0.0, 0.0, 10.0, 0.0)])
    assert np.all(np.isfinite(paper_projection(anchor, on, 20, cfg)))


def test_solver_registry():
    assert {"diffproj", "paper"} <= set(SOLVERS)
    assert resolve_solver("paper") == ("paper", SOLVERS["paper"])
    label, fn = resolve_solver("reference.solvers:paper_solver")
    assert fn is SOLVERS["paper"]
