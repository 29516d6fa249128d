"""jit, vmap, grad and their combinations; dtype in = dtype out."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffproj.config import ProjectionConfig
from diffproj.projection import ProjectionSolver, project_batch
from diffproj.qp import BehaviouralQP

P = np.array([[12.0, 14.0, 16.0, 16.0, 0.0, 2.0, 4.0, 4.0],
              [9.0, 9.0, 10.0, 10.0, 0.0, 0.0, 0.0, 0.0],
              [15.0, 15.0, 15.0, 15.0, 0.0, 0.0, -2.0, -2.0]])


def _loss(solver, scene):
    qp = BehaviouralQP()

    def loss(p, lam0):
        xi_star = qp.solve(p, jnp.asarray(scene.ego, p.dtype))
        st = solver.run(xi_star, scene, lam0=lam0)
        return jnp.sum(st.history.total) + 1e-3 * jnp.sum(st.xi**2)

    return loss


# float64 (26 s on the 2-core VM) runs with -m slow; float32 in the default run
@pytest.mark.parametrize("dtype", ["float32", pytest.param("float64", marks=pytest.mark.slow)])
def test_dtype_preserved(dtype, easy_scene):
    with jax.enable_x64(dtype == "float64"):
        p = jnp.asarray(P, dtype)
        solver = ProjectionSolver(ProjectionConfig().updated(iterations=5))
        xs = BehaviouralQP().solve(p, jnp.asarray(easy_scene.ego, dtype))
        st = project_batch(solver, xs, easy_scene)
        assert xs.dtype == st.xi.dtype == st.lam.dtype == st.history.total.dtype == jnp.dtype(dtype)
        g = jax.jit(jax.grad(_loss(solver, easy_scene)))(p[0], jnp.zeros(22, dtype))
        assert g.dtype == jnp.dtype(dtype)


def test_float32_program_has_no_float64_ops(dense_scene):
    """With x64 enabled, a float32 projection compiles to a program with no float64 op:
    a Python float in a ``jnp.where`` of the loop once made its B x K x N obstacle pass
    select in float64 and convert back (same values, slower)."""
    with jax.enable_x64(True):
        p = jnp.asarray(P, jnp.float32)
        xs = BehaviouralQP().solve(p, jnp.asarray(dense_scene.ego, jnp.float32))
        for history in (True, False):
            solver = ProjectionSolver(ProjectionConfig().updated(iterations=3, history=history))
            text = jax.jit(lambda x: project_batch(solver, x, dense_scene).xi).lower(xs).compile().as_text()
            assert "f64" not in text, f"history={history}: a float64 op in the float32 projection"


def test_jit_vmap_grad_compose_under_jit(x64, easy_scene):
    """The compositions that compile (jit of vmap of grad against grad per sample under jit,
    value_and_grad in both arguments, forward against reverse mode), in float64; the slow
    sibling below adds the eager ones."""
    solver = ProjectionSolver(ProjectionConfig().updated(iterations=8))
    loss = _loss(solver, easy_scene)
    p = jnp.asarray(P)
    lam = jnp.zeros((3, 22))
    one = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))
    per_sample = [one(p[i], lam[i]) for i in range(3)]
    np.testing.assert_allclose(jax.jit(jax.vmap(jax.grad(loss)))(p, lam), jnp.stack([g[0] for _, g in per_sample]),
                               rtol=1e-9, atol=1e-9)
    val, (gp, gl) = per_sample[0]
    assert np.isfinite(float(val)) and gl.shape == (22,) and float(jnp.max(jnp.abs(gl))) > 0
    np.testing.assert_allclose(jax.jit(jax.jacfwd(loss))(p[0], lam[0]), gp, rtol=1e-9, atol=1e-9)


@pytest.mark.slow
def test_jit_vmap_grad_compose(x64, easy_scene):
    """In float64, so that differences are those of the transforms, not of rounding."""
    solver = ProjectionSolver(ProjectionConfig().updated(iterations=8))
    loss = _loss(solver, easy_scene)
    p = jnp.asarray(P)
    lam = jnp.zeros((3, 22))
    eager = jnp.stack([jax.grad(loss)(p[i], lam[i]) for i in range(3)])
    for f in (jax.vmap(jax.grad(loss)), jax.jit(jax.vmap(jax.grad(loss))), jax.vmap(jax.jit(jax.grad(loss)))):
        np.testing.assert_allclose(f(p, lam), eager, rtol=1e-9, atol=1e-9)
    # gradient w.r.t. both arguments, and value_and_grad under jit
    val, (gp, gl) = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))(p[0], lam[0])
    assert np.isfinite(float(val)) and gp.shape == (8,) and gl.shape == (22,)
    assert float(jnp.max(jnp.abs(gp))) > 0 and float(jnp.max(jnp.abs(gl))) > 0
    # forward mode agrees with reverse mode
    jf = jax.jacfwd(loss)(p[0], lam[0])
    np.testing.assert_allclose(jf, gp, rtol=1e-9, atol=1e-9)


def test_vmap_over_scenes(easy_scene, dense_scene):
    """Different scenes (different obstacle counts) in one vmapped call."""
    from diffproj.scene import Scene

    scenes = Scene(*(jnp.stack([jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32)])
                     for a, b in zip(easy_scene, dense_scene)))
    solver = ProjectionSolver(ProjectionConfig().updated(iterations=10))
    qp = BehaviouralQP()
    p = jnp.asarray(P[:2], jnp.float32)

    def one(p, scene):
        return solver.run(qp.solve(p, scene.ego), scene).xi

    both = jax.jit(jax.vmap(one))(p, scenes)
    for i, sc in enumerate((easy_scene, dense_scene)):
        single = one(p[i], sc.astype(jnp.float32))
        np.testing.assert_allclose(both[i], single, rtol=1e-4, atol=1e-3)


def test_checkpoint_gives_same_gradient(x64, easy_scene):
    p = jnp.asarray(P[0])
    lam = jnp.zeros(22)
    plain = jax.jit(jax.grad(_loss(ProjectionSolver(ProjectionConfig().updated(iterations=20)), easy_scene)))(p, lam)
    ckpt = jax.jit(jax.grad(_loss(ProjectionSolver(ProjectionConfig().updated(iterations=20, checkpoint=True)),
                                  easy_scene)))(p, lam)
    np.testing.assert_allclose(ckpt, plain, rtol=1e-10, atol=1e-10)
