"""Gradients of the training losses through the behavioural QP and the unrolled projection.

The losses are functions of z = [p (8,), lam0 (22,)]. Central differences (float64,
Richardson-extrapolated from steps h and h/2) are compared with reverse mode (``jax.grad``)
and, along random unit directions, also (verification run) with forward mode (``jax.jvp``). Steps: 1e-6
relative for p (speeds ~10 m/s, offsets ~1 m); 1e-3 for lam0, on which the losses depend
~1e-4 as strongly as on p and almost linearly, so smaller steps mostly measure rounding
(lam0 block error, reconstruction loss, 100 iterations, built-in scene
two-lane-given-behaviour[1]: 1.4e-5 at 1e-5, 2.6e-6 at 1e-4, 1.6e-7 at 1e-3).

The projection is piecewise smooth (max/clip at the ellipse, speed, acceleration and lane
bounds), and over many unrolled iterations it can be so sensitive that no step resolves
its derivative. A comparison only counts where the differences *resolve* one: steps h and
h/2 agree (spread), and the estimates at eps and eps / 20 agree. The fast tests assert
that for their scenes; the long verification test counts and skips the unresolved cases.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffproj.basis import make_basis
from diffproj.config import ProjectionConfig
from diffproj.projection import ProjectionSolver
from diffproj.scene import Scene, make_scene
from diffproj.scene_json import builtin_scenes
from diffproj.tolerances import tolerances_for
from verify.tolerances_reference import (FD_LONG_ABOVE_TOLERANCE, FD_LONG_LEVEL, FD_LONG_SKIP_CAP, FD_SPREAD_LIMIT,
                                        FD_STEP_INPUTS, FD_STEP_MULTIPLIERS)
from verify.gradcheck import (
    DirectionalCheck,
    GradCheckResult,
    check_gradient,
    compare_gradients,
    compiled_value_and_grad,
    directional_check,
    iterates,
    kink_margin,
    reconstruction_loss,
    residual_sum_loss,
    trajectory_positions,
)

NUM_P = 8
NUM_LAM = 22
FAST_ITERATIONS = 10
# per-coordinate central-difference steps for z = [p, lam0] (see module docstring)
EPS = np.concatenate([np.full(NUM_P, FD_STEP_INPUTS), np.full(NUM_LAM, FD_STEP_MULTIPLIERS)])
# directions for the directional check: 30 gives 4 x 30 evaluations with Richardson, the
# same batch as the coordinate differences, so the vmapped loss is compiled once for both
NUM_DIRECTIONS = 30
# step along a unit direction in z (errors are relative to ||grad||)
DIRECTION_EPS = 1e-5
# finite differences whose steps h and h/2, or eps and eps / RESOLUTION_FACTOR, disagree by
# more than this (relative to the gradient) do not resolve a derivative; measured ~1e-4
# where f is smooth but curved, 1e-2 to 1 where kinks or chaos lie within the stencil
SPREAD_LIMIT = FD_SPREAD_LIMIT
RESOLUTION_FACTOR = 20.0
SCENES = {
    # ego slightly drifting and accelerating; a slow car ahead, a faster one behind-left
    "two-lane": make_scene(lanes=(-3.0, 3.0), ego=(10.0, 0.3, 0.5, 0.1),
                           obstacles=[(20.0, 0.0, 5.0, 0.0), (-15.0, 2.0, 12.0, 0.0)]),
    # ego off the road centre; three neighbours, one of them changing lanes
    "four-lane": make_scene(lanes=(-5.0, 9.0), ego=(15.0, 0.0, 0.0, 0.0),
                            obstacles=[(25.0, 0.5, 8.0, 0.0), (10.0, 4.0, 14.0, 0.0),
                                       (-20.0, -3.5, 18.0, 0.2)]),
}
P = np.array([12.0, 13.0, 14.0, 14.0, 0.2, 0.5, 1.0, 1.5])
LAM0 = 0.1 * np.sin(np.arange(NUM_LAM, dtype=np.float64))


def _expert(dtype=np.float64) -> np.ndarray:
    """A smooth expert trajectory (200,): 12 m/s, drifting 1.5 m left over the horizon."""
    t = make_basis().t
    return np.concatenate([12.0 * t, 1.5 * t / t[-1]]).astype(dtype)


def rec_z(z, scene, expert, solver):
    return reconstruction_loss(z[:NUM_P], z[NUM_P:], scene, expert, solver)


def res_z(z, scene, expert, solver):
    del expert  # same signature as rec_z, so both share the check code
    return residual_sum_loss(z[:NUM_P], z[NUM_P:], scene, solver)


LOSSES = {"reconstruction": rec_z, "residual_sum": res_z}


def _z(p=P, lam0=LAM0) -> np.ndarray:
    return np.concatenate([np.asarray(p, np.float64), np.asarray(lam0, np.float64)])


def _min_kink_margin(scene, solver, p=P, lam0=LAM0) -> dict[str, float]:
    xi_star = solver.qp.solve(jnp.asarray(p), jnp.asarray(scene.ego))
    xis, _ = iterates(xi_star, scene, solver, lam0=jnp.asarray(lam0))
    return kink_margin(xis, scene, solver)


class Check(NamedTuple):
    """One loss checked at one z: errors relative to the gradient (see verify.gradcheck)."""

    result: GradCheckResult  # at steps EPS
    p_error: float
    lam_error: float
    directional: DirectionalCheck
    unresolved: float  # max of the spreads and of the disagreement between step scales

    def errors(self) -> tuple[float, float, float]:
        return self.p_error, self.lam_error, float(np.max(self.directional.rel_error))


def _check(loss_name, scene, solver, z, direction_key, forward=True) -> Check:
    f = LOSSES[loss_name]
    args = (scene, _expert(), solver)
    result = check_gradient(f, z, EPS, args=args, richardson=True)
    finer = check_gradient(f, z, EPS / RESOLUTION_FACTOR, args=args, richardson=True)
    p_err = compare_gradients(result.autodiff[:NUM_P], result.finite_difference[:NUM_P])[0]
    lam_err = compare_gradients(result.autodiff[NUM_P:], result.finite_difference[NUM_P:])[0]
    directional = directional_check(f, z, key=direction_key, num_directions=NUM_DIRECTIONS, eps=DIRECTION_EPS,
                                    args=args, richardson=True, forward=forward, details=True)
    scales = compare_gradients(finer.finite_difference, result.finite_difference)[0]
    unresolved = max(result.relative_spread(), float(np.max(directional.spread)), scales)
    return Check(result, p_err, lam_err, directional, unresolved)


@pytest.mark.parametrize("loss_name", sorted(LOSSES))
@pytest.mark.parametrize("scene_name", sorted(SCENES))
def test_gradient_matches_finite_differences(x64, scene_name, loss_name):
    # Measured (10 iterations, float64, both scenes and losses): p errors <= 1.3e-8, lam0
    # errors <= 1.7e-7, directional <= 1.1e-9, unresolved <= 2.3e-7; forward and reverse
    # mode agree to 5e-15 relative. Smallest kink margins of the iterates (normalised
    # ellipse radius): 1.0e-3 (two-lane), 3.0e-4 (four-lane).
    scene = SCENES[scene_name]
    solver = ProjectionSolver(ProjectionConfig().updated(iterations=FAST_ITERATIONS))
    tol = tolerances_for("float64").gradient
    # forward mode only in the verification run (one compilation less here)
    check = _check(loss_name, scene, solver, _z(), direction_key=7, forward=False)
    grad = check.result.autodiff
    assert check.result.finite
    # precondition: the differences resolve a derivative (no kink between stencil points)
    assert check.unresolved <= SPREAD_LIMIT, (check.unresolved, _min_kink_margin(scene, solver))
    assert np.linalg.norm(grad[:NUM_P]) > 1e-3 and np.linalg.norm(grad[NUM_P:]) > 1e-6  # not vacuous
    assert check.p_error <= tol, (check.p_error, grad[:NUM_P], check.result.finite_difference[:NUM_P])
    assert check.lam_error <= tol, (check.lam_error, grad[NUM_P:], check.result.finite_difference[NUM_P:])
    assert np.max(check.directional.rel_error) <= tol, check.directional.rel_error


def _on_top_of_the_ego_scene(k: int = 40) -> Scene:
    """A parked car exactly where the QP trajectory for P is at sample k (t = k * 15/99 s)."""
    ego = (10.0, 0.0, 0.0, 0.0)
    basis = make_basis()
    xi = np.asarray(ProjectionSolver().qp.solve(jnp.asarray(P), jnp.asarray(ego)))
    x_k, y_k = basis.W[k] @ xi[:11], basis.W[k] @ xi[11:]
    return make_scene(lanes=(-3.0, 3.0), ego=ego, obstacles=[(x_k, y_k, 0.0, 0.0)])


DEGENERATE = {
    "zero-speed": lambda: make_scene(lanes=(-3.0, 3.0), ego=(0.0, 0.0, 0.0, 0.0),
                                     obstacles=[(20.0, 0.0, 0.0, 0.0)]),
    "zero-acceleration": lambda: make_scene(lanes=(-3.0, 3.0), ego=(10.0, 0.0, 0.0, 0.0),
                                            obstacles=[(20.0, 0.0, 5.0, 0.0)]),
    "on-top-at-t0": lambda: make_scene(lanes=(-3.0, 3.0), ego=(10.0, 0.0, 0.0, 0.0),
                                       obstacles=[(0.0, 0.0, 10.0, 0.0)]),
    "on-top-later": _on_top_of_the_ego_scene,
    "duplicates": lambda: make_scene(lanes=(-3.0, 3.0), ego=(10.0, 0.0, 0.0, 0.0),
                                     obstacles=[(15.0, 0.5, 8.0, 0.0)] * 4),
    "no-obstacles": lambda: make_scene(lanes=(-3.0, 3.0), ego=(10.0, 0.0, 0.0, 0.0)),
    "all-slots": lambda: make_scene(lanes=(-7.0, 7.0), ego=(10.0, 0.0, 0.0, 0.0),
                                    obstacles=[(-40.0 + 12.0 * i, 4.0 * ((i % 3) - 1), 10.0, 0.0)
                                               for i in range(10)]),
}


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_gradients_finite_on_degenerate_inputs(dtype):
    solver = ProjectionSolver(ProjectionConfig().updated(iterations=FAST_ITERATIONS))
    inputs = {"p": P, "p-at-rest": np.zeros(NUM_P)}
    with jax.enable_x64(dtype == "float64"):
        expert = jnp.asarray(_expert(dtype))
        for name, build in DEGENERATE.items():
            scene = build()
            for label, p in inputs.items():
                z = jnp.asarray(_z(p), dtype)
                for loss_name, f in LOSSES.items():
                    value, grad = compiled_value_and_grad(f, 3)(z, scene, expert, solver)
                    assert grad.dtype == jnp.dtype(dtype)
                    assert np.isfinite(float(value)), (name, label, loss_name)
                    assert np.all(np.isfinite(np.asarray(grad))), (name, label, loss_name, grad)


def test_on_top_scene_really_is_degenerate(x64):
    """The parked car of 'on-top-later' sits on the anchor's sample to rounding accuracy."""
    scene = _on_top_of_the_ego_scene()
    solver = ProjectionSolver(ProjectionConfig().updated(iterations=0))
    xi = solver.qp.solve(jnp.asarray(P), jnp.asarray(scene.ego))
    pos = np.asarray(trajectory_positions(xi, solver)).reshape(2, -1)[:, 40]
    assert np.max(np.abs(pos - scene.obstacles[0, :2])) < 1e-12


@pytest.mark.parametrize("loss_name", sorted(LOSSES))
def test_checkpoint_gives_the_same_gradient(x64, loss_name):
    scene = SCENES["two-lane"]
    z, expert = jnp.asarray(_z()), jnp.asarray(_expert())
    plain = ProjectionSolver(ProjectionConfig().updated(iterations=FAST_ITERATIONS))
    remat = ProjectionSolver(ProjectionConfig().updated(iterations=FAST_ITERATIONS, checkpoint=True))
    vg = compiled_value_and_grad(LOSSES[loss_name], 3)
    v0, g0 = vg(z, scene, expert, plain)
    v1, g1 = vg(z, scene, expert, remat)
    # rematerialisation may fuse differently, so equal up to rounding (measured: 2.3e-13
    # abs on gradients of norm ~30 to ~60, 10 iterations)
    assert float(v1) == pytest.approx(float(v0), rel=1e-13)
    g0, g1 = np.asarray(g0), np.asarray(g1)
    np.testing.assert_allclose(g1, g0, rtol=0, atol=1e-11 * np.max(np.abs(g0)))


# ------------------------------------------------------------------------------------------
# verification: the documented iteration count, more scenes and directions


def _verification_cases():
    cases = [(name, scene, P) for name, scene in SCENES.items()]
    for spec in builtin_scenes():
        if spec.behaviour is not None:
            cases += [(f"{spec.name}[{i}]", spec.scene, row) for i, row in enumerate(spec.behaviour)]
        else:
            ego_speed = float(spec.scene.ego[0])
            cases.append((spec.name, spec.scene, np.array([ego_speed + 1.0, ego_speed + 2.0, ego_speed + 3.0,
                                                           ego_speed + 3.0, 0.0, 0.5, 1.0, 1.0])))
    return cases


# 100 iterations (penalty growing to 1e4 over them): the levels per loss, the number of cases
# allowed above the float64 tolerance and the cap on skipped cases are in
# verify/tolerances_reference.py (FD_LONG_*), with how they were measured. On four-lane-sparse
# the residual-sum gradient differs from the finite differences by 4.6e-4 (p) and 7.1e-4
# (lam0) per coordinate while the directional check agrees to 2e-8: the tolerance stays the
# goal there (strict xfail).


def _long_gradient_errors(loss_name):
    """100 iterations (the config default), built-in scenes, 30 directions per case.

    Cases whose differences do not resolve a derivative (``Check.unresolved`` above
    SPREAD_LIMIT) are skipped and counted. An exactly zero gradient is not skipped: the
    finite differences must then vanish too (|d| <= tol * max(1, |f|) per coordinate).
    """
    solver = ProjectionSolver(ProjectionConfig())
    tol = tolerances_for("float64").gradient
    checked, skipped, zero = {}, {}, []
    for name, scene, p in _verification_cases():
        check = _check(loss_name, scene, solver, _z(p), direction_key=11)
        assert check.result.finite, name
        if not np.any(check.result.autodiff):
            zero.append(name)
            fd = np.max(np.abs(check.result.finite_difference)) / max(1.0, abs(check.result.value))
            checked[name] = (float(fd),) * 3
        elif check.unresolved > SPREAD_LIMIT:
            skipped[name] = (check.unresolved, float(np.linalg.norm(check.result.autodiff)))
        else:
            checked[name] = check.errors()
    print(f"checked (p, lam0, directional errors): "
          f"{ {k: tuple(f'{e:.1e}' for e in v) for k, v in checked.items()} }; "
          f"skipped (unresolved, |grad|): { {k: tuple(f'{e:.1e}' for e in v) for k, v in skipped.items()} }; "
          f"zero gradient: {zero}")
    assert len(skipped) <= FD_LONG_SKIP_CAP[loss_name], (sorted(skipped), FD_LONG_SKIP_CAP[loss_name])
    assert len(checked) - len(zero) >= 2, (checked, skipped, zero)  # some non-trivial gradients are compared
    return checked, skipped, tol


@pytest.mark.verification
@pytest.mark.parametrize("loss_name", sorted(LOSSES))
def test_gradient_matches_finite_differences_long(loss_name):
    """100 iterations (the config default): every resolved case within the loss's level
    (FD_LONG_LEVEL), at most FD_LONG_ABOVE_TOLERANCE of them above the float64 gradient
    tolerance, at most FD_LONG_SKIP_CAP cases skipped as unresolved."""
    checked, skipped, tol = _long_gradient_errors(loss_name)
    bad = {k: v for k, v in checked.items() if max(v) > FD_LONG_LEVEL[loss_name]}
    assert not bad, (bad, skipped)
    above = {k: v for k, v in checked.items() if max(v) > tol}
    assert len(above) <= FD_LONG_ABOVE_TOLERANCE[loss_name], above


@pytest.mark.verification
@pytest.mark.xfail(strict=True, raises=AssertionError,
                   reason="residual-sum gradient on four-lane-sparse is off by 7e-4 (FD_LONG_LEVEL)")
def test_gradient_long_residual_sum_meets_tolerance():
    checked, skipped, tol = _long_gradient_errors("residual_sum")
    bad = {k: v for k, v in checked.items() if max(v) > tol}
    assert not bad, (bad, skipped)


@pytest.mark.verification
@pytest.mark.xfail(strict=True, raises=AssertionError,
                   reason="diffproj bug: float32 forward-mode (jvp) tangents overflow to NaN "
                          "through 100 ADMM iterations when an obstacle rides on the ego; "
                          "reverse mode and float64 stay finite")
def test_forward_mode_finite_float32_obstacle_on_the_ego():
    scene = make_scene(lanes=(-3.0, 3.0), ego=(10.0, 0.0, 0.0, 0.0), obstacles=[(0.0, 0.0, 10.0, 0.0)])
    solver = ProjectionSolver(ProjectionConfig())
    p = jnp.array([10.0, 10.0, 10.0, 10.0, 0.0, 0.0, 0.0, 0.0], jnp.float32)

    def history(p):
        return solver.run(solver.qp.solve(p, jnp.asarray(scene.ego, p.dtype)), scene).history.total

    with jax.enable_x64(False):
        grad = jax.jit(jax.grad(lambda q: jnp.sum(history(q))))(p)
        _, tangent = jax.jit(lambda q: jax.jvp(history, (q,), (jnp.ones_like(q),)))(p)
    assert np.all(np.isfinite(np.asarray(grad)))  # reverse mode: finite
    assert np.all(np.isfinite(np.asarray(tangent))), np.asarray(tangent)  # forward mode: NaN (the bug)
