"""The solver's suite criteria, judged against stored references (fast: JAX only, no Ipopt).

docs/figures/compare_full.jsonl holds, per built-in suite sample, the independent reference
of the README's first command (``python -m reference.compare`` on its defaults, command in
docs/convergence.md): Ipopt from starts built from the problem alone (reference/multistart.py),
on 188 of the 192 obstacle samples, and the SOCP optimum on the 24 obstacle-free ones.

Here only the JAX side is re-run, at the defaults (1000 iterations, float64), for the ADMM
iterations alone and for the per-sample polish (``run_polished``, compare's
``--solver diffproj-polish-local``), and judged by verify/judge.py, never by the solver's own
residual. compare's default solver (the multistart polish, about 40 min over the suite) is
judged by compare itself and, on two scenes, by tests/test_multistart.py. Floors are counts:
the level reached minus MARGIN samples (a regression breaks them); goals that are not met
stay strict xfails.
"""

import numpy as np
import pytest

from diffproj.config import ProjectionConfig
from verify import tolerances_reference as TOL
from reference.suite_scores import load_stored, project_suite, scores

# The stored file: obstacle samples with a reference, and obstacle-free samples with the
# SOCP optimum (a file: exact counts, no margin).
STORED_OBSTACLE_REFERENCES = 188
STORED_OBSTACLE_SAMPLES = 192
STORED_OBSTACLE_FREE = 24
# Levels measured on the 2-core AMD EPYC VM against the stored file, as counts of the 188
# obstacle samples with a reference (converged: judged feasible, float64 bounds; headline:
# converged and within IPOPT_OBJECTIVE_RATIO of the reference) and of the 24 obstacle-free
# samples meeting the SOCP criteria.
POLISHED = {"headline": 117, "converged": 135, "obstacle_free": 24}  # run_polished (62.2 %)
ADMM = {"headline": 84, "converged": 107, "obstacle_free": 22}  # the ADMM iterations alone (44.7 %)
# MARGIN: this score (one vmapped batch of all 216 samples) and compare's (a batch of 4 per
# scene) round the ADMM's last bits differently, and so do CPUs with and without AVX-512; the
# polish from the final iterate alone moved by one sample (4-lane-dense-04 #3) with the last
# bits of that rounding, and compare's and this score have differed by one sample. Three
# samples of margin cover that with room.
MARGIN = 3


@pytest.fixture(scope="module")
def suite():
    return load_stored()


@pytest.fixture(scope="module")
def polished_scores(suite):
    out = project_suite(suite, ProjectionConfig().updated(iterations=1000), mode="polish")
    sc = scores(suite, out.xi, out.xi_star)
    print(sc)
    return sc


@pytest.fixture(scope="module")
def admm_scores(suite):
    out = project_suite(suite, ProjectionConfig().updated(iterations=1000))
    sc = scores(suite, out.xi, out.xi_star)
    print(sc)
    return sc


def _obstacle_references(suite) -> int:
    return int(np.sum(np.isfinite(suite.reference[~suite.obstacle_free])))


def test_stored_references_cover_what_they_covered(suite):
    assert int(np.sum(~suite.obstacle_free)) == STORED_OBSTACLE_SAMPLES
    assert _obstacle_references(suite) >= STORED_OBSTACLE_REFERENCES
    assert int(np.sum(np.isfinite(suite.socp[suite.obstacle_free]))) == STORED_OBSTACLE_FREE


def test_stored_references_are_independent(suite):
    assert suite.independent
    assert _obstacle_references(suite) >= TOL.REFERENCE_COVERAGE * STORED_OBSTACLE_SAMPLES


@pytest.mark.slow  # the polish of all 216 samples: about 3 min on 2 cores; test_polish checks it on one case per scene
def test_polished_suite_levels_reached(polished_scores):
    """The per-sample polish: floors at the levels reached against the independent
    references, and every obstacle-free sample at the SOCP optimum."""
    assert polished_scores["obstacle_samples_with_reference"] >= STORED_OBSTACLE_REFERENCES
    assert polished_scores["headline"] >= POLISHED["headline"] - MARGIN
    assert polished_scores["converged"] >= POLISHED["converged"] - MARGIN
    assert polished_scores["obstacle_free_passing"] >= POLISHED["obstacle_free"]  # all of them: no margin


@pytest.mark.slow
@pytest.mark.xfail(strict=True, raises=AssertionError,
                   reason="the per-sample polish reaches 117 of 188 (62.2 %): it keeps the side of each car its "
                          "ADMM path ends on; compare's default solver, the multistart polish, reaches 183")
def test_polished_suite_headline_goal(polished_scores):
    assert polished_scores["headline_fraction"] >= TOL.IPOPT_PASS_FRACTION


def test_suite_levels_reached(admm_scores):
    """The ADMM iterations alone: floors at the levels reached."""
    assert admm_scores["headline"] >= ADMM["headline"] - MARGIN
    assert admm_scores["converged"] >= ADMM["converged"] - MARGIN
    # obstacle-free-05 (a standing start): 2 of its 4 samples violate a bound by 1.7e-3 and
    # 5.5e-3 (limit 1e-3); one more sample of margin
    assert admm_scores["obstacle_free_passing"] >= ADMM["obstacle_free"] - 1


@pytest.mark.xfail(strict=True, raises=AssertionError,
                   reason="the ADMM iterations alone reach 84 of 188 (44.7 %), far from 90 %")
def test_suite_headline_goal(admm_scores):
    assert admm_scores["headline_fraction"] >= TOL.IPOPT_PASS_FRACTION


@pytest.mark.xfail(strict=True, raises=AssertionError,
                   reason="at 1000 iterations 2 obstacle-free samples (obstacle-free-05, a standing start) "
                          "violate a bound by 1.7e-3 and 5.5e-3 (limit 1e-3)")
def test_suite_obstacle_free_goal(admm_scores):
    assert admm_scores["obstacle_free_pass_fraction"] == 1.0
