"""The solver's suite criteria, judged against stored Ipopt/SOCP references (fast: JAX only).

docs/figures/compare_full.jsonl holds, per built-in suite sample, Ipopt's multi-start
reference objective and the SOCP optimum, from ``python -m reference.compare`` (its
command is in docs/convergence.md). Here only the JAX side is re-run, at the defaults
(1000 iterations, float64), for the ADMM iterations alone and for compare's default
solver (the same iterations, then ``ProjectionSolver.polish`` from several of their
iterates: ``run_polished``). Floors are the levels
reached (a regression breaks them); goals that are not met stay strict xfails.
"""

import pytest

from diffproj.config import ProjectionConfig
from diffproj.tolerances import tolerances_for
from verify import tolerances_reference as TOL
from reference.suite_scores import load_stored, project_suite, scores

# Measured with solver v2 at the defaults (docs/convergence.md, "Solver v2"), ADMM alone,
# against the references of the polished run (138 obstacle samples).
HEADLINE_FLOOR = 0.58  # measured 0.604; v1 reached 0.36
CONVERGED_FLOOR = 0.74  # measured 0.770
OBSTACLE_FREE_FLOOR = 0.875  # measured 0.917 (22 of 24)
# compare's default solver (run_polished: the polish from the ADMM iterates at POLISH_STARTS,
# the best kept): measured headline 0.942 (131 of 139, against the references of compare's run
# with it; 132 against the previous run's), converged 0.971, obstacle-free 24 of 24.
# Polishing only the final iterate gave 126 of 139 (0.906, no margin over the goal: one sample
# flips with the last bits of the ADMM's rounding).
POLISHED_HEADLINE_FLOOR = 0.93
POLISHED_CONVERGED_FLOOR = 0.95


@pytest.fixture(scope="module")
def polished_scores():
    suite = load_stored()
    obj, res, _ = project_suite(suite, ProjectionConfig(iterations=1000), mode="polish")
    out = scores(suite, obj, res, tolerances_for("float64").projection_residual)
    print(out)
    return out


def test_polished_suite_meets_the_goals(polished_scores):
    """compare's default solver: the 90 % headline and every obstacle-free sample."""
    assert polished_scores["obstacle_samples_with_reference"] >= 100
    assert polished_scores["headline_fraction"] >= TOL.IPOPT_PASS_FRACTION
    assert polished_scores["headline_fraction"] >= POLISHED_HEADLINE_FLOOR
    assert polished_scores["converged_fraction"] >= POLISHED_CONVERGED_FLOOR
    assert polished_scores["obstacle_free_pass_fraction"] == 1.0


@pytest.fixture(scope="module")
def suite_scores():
    suite = load_stored()
    obj, res, _ = project_suite(suite, ProjectionConfig(iterations=1000))
    out = scores(suite, obj, res, tolerances_for("float64").projection_residual)
    print(out)
    return out


def test_suite_levels_reached(suite_scores):
    assert suite_scores["obstacle_samples_with_reference"] >= 100
    assert suite_scores["headline_fraction"] >= HEADLINE_FLOOR
    assert suite_scores["converged_fraction"] >= CONVERGED_FLOOR
    assert suite_scores["obstacle_free_pass_fraction"] >= OBSTACLE_FREE_FLOOR


@pytest.mark.xfail(strict=True, raises=AssertionError,
                   reason="the ADMM iterations alone reach the HEADLINE_FLOOR level, not 90 %; "
                          "with the polish the goal is met (test_polished_suite_meets_the_goals)")
def test_suite_headline_goal(suite_scores):
    assert suite_scores["headline_fraction"] >= TOL.IPOPT_PASS_FRACTION


@pytest.mark.xfail(strict=True, raises=AssertionError,
                   reason="at 1000 iterations some obstacle-free samples are not yet converged")
def test_suite_obstacle_free_goal(suite_scores):
    assert suite_scores["obstacle_free_pass_fraction"] == 1.0
