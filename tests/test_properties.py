"""Hypothesis properties of the QP, the projection and the scene strategies.

Falsifying examples print as scene objects of the JSON exchange format (see
verify/strategies.py), ready to paste into a scene file.

Default run: few examples (finiteness in float32 and float64, JSON round trip, the
strategies' own promises). Verification run (``-m verification``): more examples of the
QP's KKT conditions and of what the projection does on feasible problems.

Measured facts behind the verification properties (100 iterations, float64):
* A feasible anchor is left where it is (residual <= 1e-13 at every iterate, |xi - xi*|
  <= 3e-13, in 600 cruise scenes; exactly 0 away from the v_max boundary).
* Without obstacles (a convex problem) the residual at iteration 100 never exceeded the
  one at iteration 0 by more than 2e-7 (about 5000 examples) while the velocity step still
  counted speeds in (0, 1e-6] m/s as violations; that artefact is fixed (a cruise at
  1e-12..1e-6 m/s now has c_res = 0 at every iterate and moves by <= 1e-21), so only
  ROUNDING is allowed.
* With obstacles the residual is *not* monotone and can end higher than it started, even
  where a feasible trajectory exists: COUNTEREXAMPLE_WITH_OBSTACLES (replay it with
  ``scene_from_json``) went 3.05 -> 5.50 at iteration 100 and stays at 5.36 after 3000
  iterations, although cruising at rest satisfies every constraint. So no such property
  is asserted there.
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, note, settings
from hypothesis import strategies as st

from diffproj.basis import make_basis
from diffproj.config import ProjectionConfig
from diffproj.feasibility import infeasibility_reasons
from diffproj.projection import ProjectionSolver
from diffproj.qp import BehaviouralQP, qp_matrices
from diffproj.scene_json import scene_from_json, scene_to_json
from diffproj.tolerances import tolerances_for
from verify.gradcheck import compiled_value_and_grad, project_behaviour, trajectory_positions
from verify.strategies import (
    INFEASIBLE_CORNERS,
    cruise_conflicts,
    cruise_scenes,
    feasible_scenes,
    V_MIN_CHOICES,
    examples,
    note_scene,
    scene_specs,
    scenes,
    start_violations,
)

try:  # the other helper's checker, when present, is the one the project uses
    from verify.kkt import qp_kkt_residual
except ImportError:  # pragma: no cover - fallback with the same definition
    qp_kkt_residual = None

# derandomization and the example counts of the verification profile: tests/conftest.py
FAST = settings(max_examples=examples(25), deadline=None, suppress_health_check=[HealthCheck.too_slow])
CHEAP = settings(max_examples=examples(60), deadline=None, suppress_health_check=[HealthCheck.too_slow])
THOROUGH = settings(max_examples=examples(200), deadline=None, suppress_health_check=[HealthCheck.too_slow])
#: the long no-NaN property (verification and slow): at least this many scenes
LONG = settings(max_examples=max(10_000, examples(10_000)), deadline=None,
                suppress_health_check=[HealthCheck.too_slow])

# the solver at its documented (default) iteration count
SOLVER = ProjectionSolver(ProjectionConfig())
NUM_P = 8
SOLVER_VMIN = ProjectionSolver(ProjectionConfig().updated(v_min=V_MIN_CHOICES[-1]))
# rounding: a cruise at exactly v_max evaluates to v_max + 1e-14 (measured c_res 8.8e-14,
# |xi - xi*| 2.8e-13 after 100 iterations)
ROUNDING = 1e-9

COUNTEREXAMPLE_WITH_OBSTACLES = {
    "name": "hyp-two-lane-zero-speed-cruise", "lanes": {"lower": -3.0, "upper": 3.0},
    "ego": {"vx": 0.0, "vy": 0.0, "ax": 0.0, "ay": 0.0},
    "obstacles": [{"x": -45.91139383668137, "y": -2.729186272930317, "vx": 1.000000082740371e-09, "vy": -0.99999},
                  {"x": -46.35602890516877, "y": -2.0, "vx": 4.273359223566821, "vy": -0.6565276727992828},
                  {"x": 81.85694324803774, "y": -0.2894360569215175, "vx": 0.0, "vy": 0.6},
                  {"x": 78.75605905276754, "y": 3.1038911119947108e-270, "vx": 1.457034371506634,
                   "vy": 0.16732183438801518}],
    "v_des": 4.667724437245603,
    "behaviour": [{"speeds": [1.0, 13.24325526591384, 28.014739907730018, 26.029541123812788],
                   "offsets": [-2.5670262239098625, 2.3644669293921297, 2.5905807189668266, -2.0]}],
}


def _combined_loss(z, scene, expert, solver):
    """Reconstruction MSE + summed residuals of z = [p (8,), lam0 (22,)] (one scalar to check)."""
    state = project_behaviour(z[:NUM_P], z[NUM_P:], scene, solver)
    traj = trajectory_positions(state.xi, solver)
    return jnp.mean((traj - expert) ** 2) + jnp.sum(state.history.total)


def _run(p, scene, solver=SOLVER):
    return project_behaviour(jnp.asarray(p), None, scene, solver)


_run_jit = jax.jit(lambda p, scene: _run(p, scene))
_run_anchor = jax.jit(lambda xi_star, scene: SOLVER.run(xi_star, scene))
_residual_total = jax.jit(lambda xi, scene: SOLVER.residuals(xi, scene).total)


def _cruise_coefficients(vx: float) -> np.ndarray:
    """xi (22,) of x = vx t, y = 0: Bernstein coefficients c_k = vx T k / n of a line."""
    basis = make_basis()
    n = basis.num_coefficients - 1
    cx = vx * basis.horizon * np.arange(n + 1) / n
    return np.concatenate([cx, np.zeros(n + 1)])


# ------------------------------------------------------------------------------------------
# default run


def _values_and_gradients_are_finite(spec, lam_scale, dtype, solver=SOLVER):
    note(f"dtype={dtype}, lam0 = {lam_scale} * cos(0..21), v_min={solver.config.problem.v_min}")
    t = make_basis().t
    with jax.enable_x64(dtype == "float64"):
        z = np.concatenate([spec.behaviour[0], lam_scale * np.cos(np.arange(22.0))]).astype(dtype)
        expert = np.concatenate([float(spec.scene.v_des) * t, np.zeros_like(t)]).astype(dtype)
        value, grad = compiled_value_and_grad(_combined_loss, 3)(jnp.asarray(z), spec.scene, jnp.asarray(expert),
                                                                 solver)
        assert grad.dtype == jnp.dtype(dtype)
        # the value sums every residual of the history and every sampled position of xi,
        # so it is finite only if all of them are
        assert np.isfinite(float(value)), float(value)
        assert np.all(np.isfinite(np.asarray(grad))), np.asarray(grad)


@FAST
@given(spec=scene_specs(scenes(), offset_margin=2.0), lam_scale=st.floats(-10.0, 10.0),
       dtype=st.sampled_from(["float32", "float64"]), solver=st.sampled_from([SOLVER, SOLVER_VMIN]))
def test_projection_values_and_gradients_are_finite(spec, lam_scale, dtype, solver):
    """Any scene, feasible or not (corners, junk in masked slots, v_min > 0): no NaN/inf."""
    _values_and_gradients_are_finite(spec, lam_scale, dtype, solver)


@pytest.mark.parametrize("ay", [1.175494351e-38, 1e-30, 1e-25], ids=["smallest-normal", "1e-30", "1e-25"])
def test_standing_start_with_v_min_has_a_bounded_float32_gradient(ay):
    """The example the verification profile found: the ego at rest, a lateral acceleration of
    1.2e-38 m/s^2, v_min = 1 m/s, float32. The speed bound's radial step had a derivative of
    ~ v_min / speed at speeds of ~1e-30 m/s: the gradient was NaN (7e30 at 1e-25). With the
    direction held below half of v_min (constraints.DIRECTION_FREEZE) it is 6.7-13.4 here; 1e4
    leaves a wide margin and still fails at the earlier 7e30."""
    spec = scene_from_json({"name": "standing", "lanes": {"lower": -3.0, "upper": 3.0},
                            "ego": {"vx": 0.0, "vy": 0.0, "ax": 0.0, "ay": ay}, "obstacles": [], "v_des": 0.0,
                            "behaviour": [{"speeds": [0.0] * 4, "offsets": [0.0] * 4}]})
    z = np.zeros(30, np.float32)
    expert = np.zeros(2 * make_basis().num_samples, np.float32)
    value, grad = compiled_value_and_grad(_combined_loss, 3)(jnp.asarray(z), spec.scene, jnp.asarray(expert),
                                                             SOLVER_VMIN)
    assert grad.dtype == jnp.float32 and np.isfinite(float(value))
    assert np.all(np.isfinite(np.asarray(grad))) and float(np.max(np.abs(np.asarray(grad)))) < 1e4


@pytest.mark.slow
@pytest.mark.verification
@LONG
@given(spec=scene_specs(scenes(), offset_margin=2.0), lam_scale=st.floats(-10.0, 10.0),
       dtype=st.sampled_from(["float32", "float64"]), solver=st.sampled_from([SOLVER, SOLVER_VMIN]))
def test_projection_values_and_gradients_are_finite_long(spec, lam_scale, dtype, solver):
    """The same property on >= 10,000 scenes (``-m verification`` or ``-m slow``)."""
    _values_and_gradients_are_finite(spec, lam_scale, dtype, solver)


@pytest.mark.slow
@pytest.mark.verification
@LONG
@given(spec=scene_specs(scenes(), min_behaviours=1, max_behaviours=4, offset_margin=2.0))
def test_plan_is_finite_long(spec):
    """diffproj plan's planning step on >= 10,000 scenes: finite plans and residuals."""
    from diffproj.planner import Planner

    result = Planner().plan(spec.scene, spec.behaviour.astype(np.float32), require_feasible=False)
    assert np.all(np.isfinite(np.asarray(result.xi)))
    assert all(np.all(np.isfinite(np.asarray(h))) for h in result.history)


@CHEAP
@given(spec=scene_specs(scenes(), min_behaviours=0, max_behaviours=3, offset_margin=1.0))
def test_scene_json_round_trip(spec):
    """scene_to_json -> json text -> scene_from_json gives back the same arrays exactly."""
    text = json.dumps(scene_to_json(spec))
    back = scene_from_json(json.loads(text))
    assert back.name == spec.name
    # the format lists real neighbours only: compare the canonical (prefix-mask) scene
    real = np.asarray(spec.scene.mask) > 0
    k = int(real.sum())
    np.testing.assert_array_equal(np.asarray(back.scene.obstacles)[:k], np.asarray(spec.scene.obstacles)[real])
    np.testing.assert_array_equal(np.asarray(back.scene.mask), np.sort(np.asarray(spec.scene.mask))[::-1])
    for field in ("ego", "lanes", "v_des"):
        np.testing.assert_array_equal(np.asarray(getattr(back.scene, field)), np.asarray(getattr(spec.scene, field)),
                                      err_msg=field)
    if spec.behaviour is None:
        assert back.behaviour is None
    else:
        np.testing.assert_array_equal(back.behaviour, spec.behaviour)
    assert repr(spec) == text  # a falsifying example prints as this very JSON


@CHEAP
@given(scene=scenes())
def test_strategy_labels_are_true(scene):
    """Corner cases named infeasible are infeasible at t = 0, per both feasibility checks."""
    note_scene(scene)
    corner = scene.name.split("-lane-", 1)[1]
    if corner in INFEASIBLE_CORNERS:
        assert start_violations(scene), corner
        assert infeasibility_reasons(scene), corner


@CHEAP
@given(scene=feasible_scenes())
def test_feasible_scenes_are_feasible_at_start(scene):
    assert start_violations(scene) == []
    assert infeasibility_reasons(scene) == []  # diffproj's own check agrees


@CHEAP
@given(scene=cruise_scenes())
def test_cruise_scenes_have_a_feasible_witness(scene):
    """The cruise x = vx t, y = 0 satisfies the equalities and every constraint."""
    assert not np.any(cruise_conflicts(scene))
    with jax.enable_x64(True):
        xi = _cruise_coefficients(float(scene.ego[0]))
        mats = qp_matrices()
        b = np.asarray(BehaviouralQP().rhs(jnp.asarray(scene.ego)))
        np.testing.assert_allclose(mats.A @ xi, b, atol=1e-9)
        total = float(_residual_total(jnp.asarray(xi), scene))
    assert total <= ROUNDING, total


# ------------------------------------------------------------------------------------------
# verification run


def _qp_kkt(xi, nu, p, ego) -> tuple[float, float]:
    """(stationarity, primal) scaled KKT residuals of the behavioural QP, in float64."""
    if qp_kkt_residual is not None:
        res = qp_kkt_residual(xi, nu, p, ego)
        return res["stationarity"], res["primal"]
    mats = qp_matrices()
    xi, nu, p = (np.asarray(a, np.float64) for a in (xi, nu, p))
    q = mats.L @ p
    b = np.asarray(BehaviouralQP().rhs(jnp.asarray(ego, jnp.float64)), np.float64)
    stat = np.linalg.norm(mats.Q @ xi + q + mats.A.T @ nu) / max(np.linalg.norm(mats.Q, 2) * np.linalg.norm(xi)
                                                                 + np.linalg.norm(q), 1.0)
    return float(stat), float(np.linalg.norm(mats.A @ xi - b) / max(1.0, np.linalg.norm(b)))


@pytest.mark.verification
@THOROUGH
@given(spec=scene_specs(scenes(), offset_margin=3.0, speeds=(0.0, 40.0)),
       dtype=st.sampled_from(["float32", "float64"]))
def test_qp_kkt_residual_is_tiny(spec, dtype):
    """Q xi + q + A^T nu ~ 0 and A xi = b for every generated input (scaled, see tolerances)."""
    tol = tolerances_for(dtype).qp_kkt
    qp = BehaviouralQP()
    p = jnp.asarray(spec.behaviour[0], dtype)
    ego = jnp.asarray(spec.scene.ego, dtype)
    stat, primal = _qp_kkt(qp.solve(p, ego), qp.multipliers(p, ego), np.asarray(p, np.float64),
                           np.asarray(ego, np.float64))
    assert stat <= tol, stat
    assert primal <= tol, primal


@pytest.mark.verification
@THOROUGH
@given(scene=cruise_scenes())
def test_feasible_anchor_is_a_fixed_point(scene):
    """Projecting an anchor that already satisfies everything changes nothing."""
    vx = float(scene.ego[0])
    xi_star = jnp.asarray(_cruise_coefficients(vx))
    state = _run_anchor(xi_star, scene)
    history = np.asarray(state.history.total)
    assert np.max(history) <= ROUNDING, history
    np.testing.assert_allclose(np.asarray(state.xi), np.asarray(xi_star), rtol=0, atol=ROUNDING)


def _feasible_anchor(xi_qp: np.ndarray, scene) -> np.ndarray:
    """A feasible anchor between the cruise witness xi_c and the QP output:
    xi_c + t (xi_qp - xi_c) with the largest t in {1, 1/2, ..., 2^-12, 0} whose c_res is 0
    (both satisfy A xi = b, so every such point does)."""
    xi_c = _cruise_coefficients(float(scene.ego[0]))
    for t in [2.0 ** -k for k in range(13)]:
        xi = xi_c + t * (xi_qp - xi_c)
        if float(_residual_total(jnp.asarray(xi), scene)) == 0.0:
            return xi
    return xi_c


@pytest.mark.verification
@THOROUGH
@given(spec=scene_specs(cruise_scenes()))
def test_feasible_anchor_between_qp_output_and_witness_is_a_fixed_point(spec):
    """A feasible anchor (constructed, so the property always asserts) is returned unchanged."""
    xi_qp = np.asarray(BehaviouralQP().solve(jnp.asarray(spec.behaviour[0]), jnp.asarray(spec.scene.ego)))
    xi_star = _feasible_anchor(xi_qp, spec.scene)
    note(f"anchor residual {float(_residual_total(jnp.asarray(xi_star), spec.scene))}")
    state = _run_anchor(jnp.asarray(xi_star), spec.scene)
    history = np.asarray(state.history.total)
    assert np.max(history) <= ROUNDING, history
    np.testing.assert_allclose(np.asarray(state.xi), xi_star, rtol=0, atol=ROUNDING)


@pytest.mark.verification
@THOROUGH
@given(spec=scene_specs(cruise_scenes(max_obstacles=0), offset_margin=2.0))
def test_residual_does_not_grow_without_obstacles(spec):
    """Convex case (lanes, speed, acceleration only; a feasible trajectory exists): the
    residual at the documented iteration count is at most the QP output's."""
    history = np.asarray(_run_jit(jnp.asarray(spec.behaviour[0]), spec.scene).history.total)
    assert history[-1] <= history[0] + ROUNDING, (history[0], history[-1])
