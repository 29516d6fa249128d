"""Batch restarts of a planning step (diffproj/restarts.py, ``Planner.project``) and the
planner-mode criterion: float32, batch 1000, 100 iterations, four-lane-dense, the published
grid; the share of samples with c_res <= 1e-2 at least twice the 3.7 % that an ADMM with a
fixed penalty and a Euclidean obstacle penalty reached (docs/convergence.md)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffproj.behaviour import default_grid
from diffproj.config import PlannerConfig, ProjectionConfig, RestartConfig
from diffproj.planner import Planner
from diffproj.projection import ProjectionSolver, SolverState, project_batch
from diffproj.restarts import restart_states
from diffproj.scene_json import builtin_scenes

FIXED_PENALTY_SHARE = 0.037  # the fixed-penalty, Euclidean-metric ADMM in planner mode
PLANNER_MODE_GOAL = 2 * FIXED_PENALTY_SHARE
SHARE_ALONE_FLOOR = 0.035  # each sample on its own: measured 3.9 %


def _planner_mode(restart: RestartConfig):
    spec = next(s for s in builtin_scenes() if s.name == "four-lane-dense")
    planner = Planner(PlannerConfig(projection=ProjectionConfig().updated(iterations=100, history=False), restart=restart))
    p = jnp.asarray(default_grid(spec.scene, 1000), jnp.float32)
    result = planner.plan(spec.scene.astype(jnp.float32), p)
    assert result.xi.dtype == jnp.float32
    return np.asarray(result.residual.total), np.asarray(result.xi), np.asarray(result.restarted)


@pytest.fixture(scope="module")
def with_restarts():
    return _planner_mode(RestartConfig())


def test_planner_mode_share_meets_its_goal(with_restarts):
    res, _, restarted = with_restarts
    assert np.mean(res <= 1e-2) >= PLANNER_MODE_GOAL  # measured 68.1 %
    assert restarted.sum() > 0


def test_restarted_answers_are_not_copies_of_their_donors(with_restarts):
    res, xi, restarted = with_restarts
    ok = (res <= 1e-2) & restarted
    distinct = len(np.unique(np.round(xi[ok], 2), axis=0))
    assert distinct >= 0.9 * ok.sum()  # measured: every one distinct at 1 cm


def test_planner_mode_share_of_samples_on_their_own_floor():
    res, _, restarted = _planner_mode(RestartConfig(at=0.0))
    assert not restarted.any()
    assert np.mean(res <= 1e-2) >= SHARE_ALONE_FLOOR


def _toy_state(batch, n=4):
    xi = jnp.arange(batch * n, dtype=jnp.float32).reshape(batch, n)
    return SolverState(xi=xi, dual=(xi * 10.0,), iteration=jnp.full(batch, 7, jnp.int32),
                       ramp=jnp.full(batch, 20, jnp.int32))


def test_restart_takes_the_nearest_feasible_donor():
    state = _toy_state(5)
    residual = jnp.asarray([0.0, 5.0, 0.005, 3.0, 0.2])  # 0.2: converging, below ``above``
    anchors = jnp.asarray([[0.0, 0], [9.0, 0], [10.0, 0], [1.0, 0], [9.5, 0]])
    new, restarted = restart_states(state, residual, anchors, RestartConfig())
    assert np.array_equal(np.asarray(restarted), [False, True, False, True, False])
    expected = np.asarray(state.xi)[[0, 2, 2, 0, 4]]
    assert np.array_equal(np.asarray(new.xi), expected)
    assert np.array_equal(np.asarray(new.dual[0]), 10.0 * expected)
    assert np.array_equal(np.asarray(new.iteration), [7] * 5)


def test_no_feasible_sample_or_nan_residual_restarts_nothing():
    state = _toy_state(3)
    anchors = jnp.zeros((3, 2))
    for residual in ([1.0, 2.0, 3.0], [jnp.nan, 2.0, 3.0]):
        new, restarted = restart_states(state, jnp.asarray(residual), anchors, RestartConfig())
        assert not np.asarray(restarted).any()
        assert np.array_equal(np.asarray(new.xi), np.asarray(state.xi))
    new, restarted = restart_states(state, jnp.asarray([jnp.nan, 0.0, 3.0]), anchors, RestartConfig())
    assert np.array_equal(np.asarray(restarted), [True, False, True])  # a NaN sample is restarted


def test_without_restarts_the_split_run_is_the_plain_run(easy_scene, x64):
    """With no sample above ``above`` nothing restarts; the two halves of the run, history
    included, are then the plain run."""
    scene = easy_scene.astype(jnp.float64)
    planner = Planner(PlannerConfig(projection=ProjectionConfig().updated(iterations=60), restart=RestartConfig(above=1e6)))
    p = jnp.asarray(default_grid(scene, 6), jnp.float64)
    xi_star = planner.behaviour_anchors(scene, p)
    state, restarted = jax.jit(planner.project)(scene, xi_star)
    plain = project_batch(ProjectionSolver(planner.config.projection), xi_star, scene)
    assert not np.asarray(restarted).any()
    assert state.history.total.shape == plain.history.total.shape == (6, 61)
    np.testing.assert_allclose(np.asarray(state.xi), np.asarray(plain.xi), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(np.asarray(state.history.total), np.asarray(plain.history.total),
                               rtol=1e-10, atol=1e-12)


def test_history_follows_the_restarted_path():
    """With history, entry ``at x iterations`` of a restarted sample is its donor's violation
    there, which was feasible."""
    spec = next(s for s in builtin_scenes() if s.name == "four-lane-dense")
    config = PlannerConfig(projection=ProjectionConfig().updated(iterations=40))
    scene = spec.scene.astype(jnp.float32)
    xi_star = Planner(config).behaviour_anchors(scene, jnp.asarray(default_grid(spec.scene, 1000), jnp.float32))
    state, restarted = jax.jit(Planner(config).project)(scene, xi_star)
    history, restarted = np.asarray(state.history.total), np.asarray(restarted)
    assert history.shape == (1000, 41) and restarted.any()
    first = int(round(config.restart.at * 40))
    assert np.all(history[restarted, first] <= config.restart.residual)


def test_restart_config_checks_its_fields():
    for bad in ({"at": 1.0}, {"at": -0.1}, {"residual": -1.0}, {"donors": 0}, {"at": float("nan")},
                {"above": 0.001}):
        with pytest.raises(ValueError, match="RestartConfig"):
            RestartConfig(**bad)
    assert PlannerConfig.from_dict({"restart": {"at": 0.25}}).restart.at == 0.25
