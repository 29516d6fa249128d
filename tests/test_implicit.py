"""Implicit differentiation of the polished projection (diffproj/implicit.py): against
central finite differences and against the gradient unrolled through many iterations."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffproj.config import ProjectionConfig
from diffproj.implicit import project_implicit
from diffproj.projection import ProjectionSolver
from diffproj.projection.polish import polish
from diffproj.qp import BehaviouralQP
from diffproj.scene import make_scene
from diffproj.tolerances import tolerances_for
from verify.kkt import projection_constraints

TOL64 = tolerances_for("float64")
SOLVER = ProjectionSolver(ProjectionConfig().updated(iterations=300))
SCENES = [
    make_scene(lanes=(-7.0, 7.0), ego=(12.0, 0.0, 0.0, 0.0), obstacles=[(25.0, 0.0, 8.0, 0.0)]),
    make_scene(lanes=(-7.0, 7.0), ego=(10.0, 0.0, 0.0, 0.0),
               obstacles=[(20.0, 0.0, 9.0, 0.0), (30.0, 3.5, 11.0, 0.0)]),
]
FD_STEP = 1e-5  # m-scale coefficients; the re-polished map is smooth at this scale
# a row counts as active within this of its bound (in its unit); the polished answers meet
# their active rows to ~1e-9 (the polish's interior-point QPs, tests/test_polish.py)
ACTIVE_TOL = 1e-6


@jax.jit
def _weighted_grad(x, scene, w):
    """Gradient of w . xi(x) and xi(x) itself, from one compilation."""
    def value(xx):
        xi = project_implicit(SOLVER, xx, scene)
        return jnp.dot(w, xi), xi
    return jax.grad(value, has_aux=True)(x)


@jax.jit
def _repolished_value(x, scene, base, w):
    return jnp.dot(w, polish(SOLVER, x, scene, base).xi)


def _anchor(scene, rng):
    p = np.concatenate([rng.uniform(8.0, 22.0, 4), rng.uniform(-4.0, 4.0, 4)])
    return BehaviouralQP().solve(jnp.asarray(p), jnp.asarray(scene.ego))


# scene 0 runs with -m slow; scene 1 (40 s on one core of the 2-core VM) in the default run
@pytest.mark.parametrize("scene_index", [pytest.param(0, marks=pytest.mark.slow), 1])
def test_implicit_gradient_matches_finite_differences(x64, scene_index):
    """Directional derivatives of w . xi(xi*) for random w and directions. The finite
    differences re-polish from the base solution, so they see the same KKT point."""
    scene = SCENES[scene_index]
    rng = np.random.default_rng(scene_index)
    for _ in range(2):
        xs = _anchor(scene, rng)
        w = jnp.asarray(rng.normal(size=xs.shape[0]))
        grad, base = _weighted_grad(xs, scene, w)
        assert float(SOLVER.residuals(base, scene).total) <= TOL64.projection_residual  # converged problem
        # not vacuous: at least one constraint is active at the base solution (judged from the
        # definitions, verify.judge), so the implicit map is not the identity there
        g = projection_constraints(np.asarray(base), scene, SOLVER.config).stacked()[0]
        assert np.sum(np.abs(g) <= ACTIVE_TOL) >= 1, np.max(g)

        def value(x):
            return _repolished_value(x, scene, base, w)

        for _ in range(2):
            d = rng.normal(size=xs.shape[0])
            d = jnp.asarray(d / np.linalg.norm(d))
            fd = float(value(xs + FD_STEP * d) - value(xs - FD_STEP * d)) / (2 * FD_STEP)
            got = float(grad @ d)
            assert abs(got - fd) <= TOL64.implicit_gradient * max(1.0, abs(fd)), (got, fd)


def test_implicit_gradient_is_a_projection_onto_the_active_tangent_space(x64):
    """d xi / d xi* is symmetric with eigenvalues in [0, 1] up to the curvature terms, and
    not the identity when a constraint is active: the obstacle removes a direction."""
    scene = SCENES[0]
    xs = _anchor(scene, np.random.default_rng(5))
    J = jax.jit(jax.jacrev(lambda x: project_implicit(SOLVER, x, scene)))(xs)
    J = np.asarray(J)
    np.testing.assert_allclose(J, J.T, atol=1e-8)
    eig = np.linalg.eigvalsh(0.5 * (J + J.T))
    assert eig.min() >= -1e-8
    assert np.sum(eig > 1e-6) < xs.shape[0]  # some directions are pinned


@pytest.mark.slow  # 39 s on the 2-core VM; the composition with jit/vmap/grad is also in test_transforms
def test_implicit_gradient_vmaps(x64):
    scene = SCENES[1]
    rng = np.random.default_rng(7)
    xs = jnp.stack([_anchor(scene, rng) for _ in range(3)])
    grads = jax.jit(jax.vmap(jax.grad(lambda x: jnp.sum(project_implicit(SOLVER, x, scene) ** 2))))(xs)
    assert grads.shape == xs.shape and bool(jnp.all(jnp.isfinite(grads)))
    one = jax.jit(jax.grad(lambda x: jnp.sum(project_implicit(SOLVER, x, scene) ** 2)))(xs[1])
    np.testing.assert_allclose(np.asarray(grads[1]), np.asarray(one), rtol=1e-9, atol=1e-9)


# Unrolled gradient of run() against the implicit one, one-obstacle scene, float64:
# measured relative differences 1.1e-3 (1000 iterations), 2.6e-5 (3000), 7.3e-10 (10000),
# while the ADMM answer approaches the polished one (1.5e-3, 6.7e-6, 2.5e-10 max-norm).
UNROLLED_ITERATIONS = 3000
UNROLLED_AGREEMENT = 1e-4


@pytest.mark.verification
def test_unrolled_gradient_converges_to_the_implicit_one():
    scene = SCENES[0]
    rng = np.random.default_rng(0)
    xs = _anchor(scene, rng)
    w = jnp.asarray(rng.normal(size=xs.shape[0]))
    implicit, _ = _weighted_grad(xs, scene, w)
    long_run = ProjectionSolver(ProjectionConfig().updated(iterations=UNROLLED_ITERATIONS))
    unrolled = jax.jit(jax.grad(lambda x: jnp.dot(w, long_run.run(x, scene).xi)))(xs)
    rel = float(jnp.linalg.norm(unrolled - implicit) / jnp.linalg.norm(implicit))
    assert rel <= UNROLLED_AGREEMENT, rel


# float32 against float64, the six anchors of test_implicit_gradient_matches_finite_differences
# plus one more each (seeds 0 and 1, three anchors per scene). Measured relative differences:
# scene 0: 0.42, 1.3e-4, 2.4e-5; scene 1: 0.14, 9.5e-8, 0.21. Where they differ, the float32
# polish ends with another active set: its sub-QPs stop with multipliers of about 1e-3 on
# inactive rows and slacks of 1e-5 to 1e-3 on active ones (before the slack test in
# implicit.solution_jacobian every row counted as active and the gradient was exactly zero).
def _float32_agreement():
    out = []
    for si, scene in enumerate(SCENES):
        rng = np.random.default_rng(si)
        s32 = scene.astype(jnp.float32)
        for _ in range(3):
            xs = _anchor(scene, rng)
            w = jnp.asarray(rng.normal(size=xs.shape[0]))
            g64, _ = _weighted_grad(xs, scene, w)
            g32, _ = _weighted_grad(xs.astype(jnp.float32), s32, w.astype(jnp.float32))
            assert g32.dtype == jnp.float32 and bool(jnp.all(jnp.isfinite(g32)))
            assert float(jnp.linalg.norm(g32)) > 0.0
            out.append(float(jnp.linalg.norm(g32 - g64) / jnp.linalg.norm(g64)))
    return out


@pytest.mark.verification
def test_float32_implicit_gradient_is_nonzero_and_mostly_agrees_with_float64(x64):
    errors = _float32_agreement()
    assert sum(e <= 1e-3 for e in errors) >= 3, errors  # the level reached: 3 of 6
    assert max(errors) <= 0.5, errors


@pytest.mark.verification
@pytest.mark.xfail(strict=True, raises=AssertionError,
                   reason="float32 polish picks another active set on 3 of 6 anchors (0.14-0.42)")
def test_float32_implicit_gradient_agrees_with_float64_everywhere(x64):
    errors = _float32_agreement()
    assert max(errors) <= tolerances_for("float32").implicit_gradient, errors
