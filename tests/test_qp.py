import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffproj.qp import BehaviouralQP, equality_rhs, qp_matrices
from diffproj.tolerances import tolerances_for

from .conftest import random_behaviours


def _kkt(p, ego, xi, nu):
    m = qp_matrices()
    q = m.L @ p
    b = np.asarray(equality_rhs(jnp.asarray(ego)))
    stat = np.linalg.norm(m.Q @ xi + q + m.A.T @ nu) / (np.linalg.norm(m.Q, 2) * np.linalg.norm(xi) + np.linalg.norm(q))
    prim = np.linalg.norm(m.A @ xi - b) / max(1.0, np.linalg.norm(b))
    return stat, prim


def test_kkt_residual_float64(x64, rng):
    qp = BehaviouralQP()
    tol = tolerances_for("float64").qp_kkt
    for _ in range(25):
        p = random_behaviours(rng, 1, lanes=(-8, 8), speeds=(0, 35))[0]
        ego = np.array([rng.uniform(0, 30), rng.uniform(-2, 2), rng.uniform(-4, 4), rng.uniform(-2, 2)])
        xi = np.asarray(qp.solve(jnp.asarray(p), jnp.asarray(ego)))
        nu = np.asarray(qp.multipliers(jnp.asarray(p), jnp.asarray(ego)))
        assert xi.dtype == np.float64
        stat, prim = _kkt(p, ego, xi, nu)
        assert stat <= tol and prim <= tol, (stat, prim)


def test_float32_close_to_float64(rng):
    qp = BehaviouralQP()
    p = random_behaviours(rng, 64, lanes=(-7, 7))
    ego = np.array([12.0, 0.3, 0.5, 0.0])
    xi32 = np.asarray(qp.solve(jnp.asarray(p, jnp.float32), jnp.asarray(ego, jnp.float32)))
    assert xi32.dtype == np.float32
    with jax.enable_x64(True):
        xi64 = np.asarray(qp.solve(jnp.asarray(p), jnp.asarray(ego)))
    rel = np.max(np.abs(xi32 - xi64)) / max(1.0, np.max(np.abs(xi64)))
    assert rel <= tolerances_for("float32").qp_solution


def test_equalities_and_tracking(x64):
    """Initial state is pinned, yd(T) = 0, and a constant set-point is tracked."""
    qp = BehaviouralQP()
    from diffproj.basis import make_basis

    basis = make_basis()
    p = np.array([15.0] * 4 + [2.0] * 4)
    ego = np.array([10.0, 0.5, 1.0, -0.2])
    xi = np.asarray(qp.solve(jnp.asarray(p), jnp.asarray(ego)))
    cx, cy = xi[:11], xi[11:]
    np.testing.assert_allclose([basis.W[0] @ cx, basis.Wd[0] @ cx, basis.Wdd[0] @ cx], [0, 10, 1], atol=1e-9)
    np.testing.assert_allclose([basis.W[0] @ cy, basis.Wd[0] @ cy, basis.Wdd[0] @ cy, basis.Wd[-1] @ cy],
                               [0, 0.5, -0.2, 0.0], atol=1e-9)
    assert abs(basis.Wd[60] @ cx - 15.0) < 0.5  # speed reached mid-horizon
    assert abs(basis.W[60] @ cy - 2.0) < 0.2  # lateral offset reached


def test_broadcasting_matches_loop(rng):
    qp = BehaviouralQP()
    p = jnp.asarray(random_behaviours(rng, 5), jnp.float32)
    ego = jnp.asarray([10.0, 0.0, 0.0, 0.0], jnp.float32)
    batched = qp.solve(p, ego)
    looped = jnp.stack([qp.solve(pi, ego) for pi in p])
    np.testing.assert_allclose(batched, looped, rtol=1e-6, atol=1e-5)
    vm = jax.vmap(qp.solve, in_axes=(0, None))(p, ego)
    np.testing.assert_allclose(batched, vm, rtol=1e-6, atol=1e-5)


def test_matrices_computed_once():
    assert qp_matrices() is qp_matrices()
    with pytest.raises(ValueError):
        qp_matrices().Q[0, 0] = 1.0  # read-only: nobody mutates the cached factorisation
