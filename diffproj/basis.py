"""Bernstein polynomial trajectory basis.

A trajectory axis is ``x(t) = sum_k c_k B_{k,n}(t / t_fin)``. Sampled at ``num`` instants this
is ``x = W c`` with ``W`` of shape (num, n + 1); ``Wd`` and ``Wdd`` give the first and second
time derivatives (units 1/s and 1/s^2 per unit of c). Matrices are built once in float64
with NumPy (closed-form derivatives, no finite differences) and cast where they are used.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import numpy as np
from scipy.special import comb

from .config import BasisConfig


def _bernstein(degree: int, s: np.ndarray) -> np.ndarray:
    """B_{k,degree}(s) for k = 0..degree, shape (len(s), degree + 1); zero for degree < 0."""
    s = np.asarray(s, dtype=np.float64)[:, None]
    if degree < 0:
        return np.zeros((s.shape[0], 0))
    k = np.arange(degree + 1)[None, :]
    return comb(degree, k) * s**k * (1.0 - s) ** (degree - k)


def bernstein_matrices(degree: int, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Values, first and second derivatives w.r.t. s of the degree-n basis at s in [0, 1]."""
    n = degree
    b0 = _bernstein(n, s)
    m = len(np.atleast_1d(s))
    # d/ds B_{k,n} = n (B_{k-1,n-1} - B_{k,n-1})
    b1 = np.zeros((m, n + 1))
    if n >= 1:
        low = _bernstein(n - 1, s)
        b1[:, 1:] += n * low
        b1[:, :-1] -= n * low
    # d2/ds2 B_{k,n} = n (n - 1) (B_{k-2,n-2} - 2 B_{k-1,n-2} + B_{k,n-2})
    b2 = np.zeros((m, n + 1))
    if n >= 2:
        low2 = _bernstein(n - 2, s)
        f = n * (n - 1)
        b2[:, 2:] += f * low2
        b2[:, 1:-1] -= 2 * f * low2
        b2[:, :-2] += f * low2
    return b0, b1, b2


class Basis(NamedTuple):
    """Sampled basis in float64: ``t`` (num,) in s; ``W``, ``Wd``, ``Wdd`` (num, n + 1)."""

    t: np.ndarray
    W: np.ndarray
    Wd: np.ndarray
    Wdd: np.ndarray
    horizon: float

    @property
    def num_samples(self) -> int:
        return self.W.shape[0]

    @property
    def num_coefficients(self) -> int:
        return self.W.shape[1]

    @property
    def stacked(self) -> np.ndarray:
        """[W; Wd; Wdd], shape (3 num, n + 1): positions, velocities, accelerations at once."""
        return np.concatenate([self.W, self.Wd, self.Wdd], axis=0)

    def evaluate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Basis and its time derivatives at arbitrary times t (s), clipped to the horizon."""
        s = np.clip(np.asarray(t, dtype=np.float64) / self.horizon, 0.0, 1.0)
        b0, b1, b2 = bernstein_matrices(self.num_coefficients - 1, np.atleast_1d(s))
        return b0, b1 / self.horizon, b2 / self.horizon**2


def evaluate_axes(xi, M):
    """(x, y) = (c_x M^T, c_y M^T) for coefficients xi (..., 2n) = [c_x, c_y].

    ``M`` is a basis matrix (num, n) (W, Wd, Wdd or one from ``Basis.evaluate``: positions
    in m, velocities in m/s, accelerations in m/s^2) or a single row (n,), which gives
    (...)-shaped values. NumPy in, NumPy out; JAX in, JAX out (cast M to xi's dtype first).
    """
    n = M.shape[-1]
    return xi[..., :n] @ M.T, xi[..., n:] @ M.T


@functools.lru_cache(maxsize=32)
def make_basis(config: BasisConfig = BasisConfig()) -> Basis:
    """Basis for a config (cached: configs are hashable and the matrices read-only)."""
    t = np.linspace(0.0, config.horizon, config.num_samples)
    b0, b1, b2 = bernstein_matrices(config.degree, t / config.horizon)
    mats = [b0, b1 / config.horizon, b2 / config.horizon**2]
    for m in mats:
        m.setflags(write=False)
    t.setflags(write=False)
    return Basis(t=t, W=mats[0], Wd=mats[1], Wdd=mats[2], horizon=float(config.horizon))
