import numpy as np
import pytest

from diffproj.basis import bernstein_matrices, make_basis
from diffproj.config import BasisConfig


def test_shapes_and_partition_of_unity():
    basis = make_basis()
    assert basis.W.shape == (100, 11) and basis.Wd.shape == (100, 11) and basis.Wdd.shape == (100, 11)
    np.testing.assert_allclose(basis.W.sum(axis=1), 1.0, atol=1e-14)
    # derivatives of a constant are zero
    np.testing.assert_allclose(basis.Wd.sum(axis=1), 0.0, atol=1e-12)
    np.testing.assert_allclose(basis.Wdd.sum(axis=1), 0.0, atol=1e-12)


@pytest.mark.parametrize("degree", [3, 10, 15])
def test_derivatives_match_finite_differences(degree):
    cfg = BasisConfig(degree=degree, horizon=15.0, num_samples=50)
    basis = make_basis(cfg)
    h = 1e-5
    t = basis.t[1:-1]
    w_plus, _, _ = basis.evaluate(t + h)
    w_minus, _, _ = basis.evaluate(t - h)
    w0, wd, wdd = basis.evaluate(t)
    np.testing.assert_allclose((w_plus - w_minus) / (2 * h), wd, atol=1e-7)
    np.testing.assert_allclose((w_plus - 2 * w0 + w_minus) / h**2, wdd, atol=1e-4)
    np.testing.assert_allclose(wd, basis.Wd[1:-1], atol=1e-13)


def test_linear_trajectory_is_exact():
    """x(t) = v t has Bernstein coefficients v T k / n; its derivative is v everywhere."""
    basis = make_basis()
    n = basis.num_coefficients - 1
    c = 12.0 * basis.horizon * np.arange(n + 1) / n
    np.testing.assert_allclose(basis.W @ c, 12.0 * basis.t, atol=1e-10)
    np.testing.assert_allclose(basis.Wd @ c, 12.0, atol=1e-10)
    np.testing.assert_allclose(basis.Wdd @ c, 0.0, atol=1e-9)


def test_low_degree_closed_form():
    b0, b1, b2 = bernstein_matrices(2, np.array([0.0, 0.5, 1.0]))
    np.testing.assert_allclose(b0[1], [0.25, 0.5, 0.25])
    np.testing.assert_allclose(b1[0], [-2.0, 2.0, 0.0])
    np.testing.assert_allclose(b2[2], [2.0, -4.0, 2.0])
