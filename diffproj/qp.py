"""Behavioural QP (paper eq. 3-4): behavioural inputs p -> trajectory coefficients xi*.

minimize  1/2 xi^T Q xi + q(p)^T xi   subject to   A xi = b(ego)

with xi = [c_x, c_y] (2 (n + 1),), p = [v_1..v_m, y_1..y_m] (one desired speed and lateral
offset per horizon segment). The cost is separable in x and y and q is linear in p, so the
minimiser is an affine map ``xi* = P p + B b``. P and B are computed once per configuration
in float64 (LU plus refinement) and then cast: a solve is two small matrix products.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ._linalg import equality_qp_maps
from .basis import Basis, make_basis
from .config import BasisConfig, BehaviourConfig


def segment_matrix(num_samples: int, num_segments: int) -> np.ndarray:
    """S (num, m): S[i, j] = 1 when sample i lies in horizon segment j (equal-length blocks)."""
    seg = (np.arange(num_samples) * num_segments) // num_samples
    return (seg[:, None] == np.arange(num_segments)[None, :]).astype(np.float64)


class QPMatrices(NamedTuple):
    """float64 data of the QP; q = L p and b = [0, vx, ax, 0, vy, ay, (0)] for an ego state."""

    Q: np.ndarray  # (2n, 2n)
    L: np.ndarray  # (2n, 2m)
    A: np.ndarray  # (mx + my, 2n), block diagonal
    num_eq_x: int
    P: np.ndarray  # (2n, 2m) solution map for p
    B: np.ndarray  # (2n, mx + my) solution map for b
    nu_P: np.ndarray  # equality multipliers' dependence on p
    nu_B: np.ndarray  # and on b


def axis_cost(basis: Basis, S: np.ndarray, cfg: BehaviourConfig, axis: str) -> tuple[np.ndarray, np.ndarray]:
    """(Q (n, n), L (n, m)) float64 of the tracking cost of one axis ("x" or "y") of the
    behavioural QP: 1/2 c^T Q c + (L s)^T c + const for coefficients c (n,) and set-points
    s (m,) (speeds in m/s for x, offsets in m for y); S (num, m) is ``segment_matrix``.
    Public: Batch-MPC builds its goal QPs on the same costs."""
    W, Wd, Wdd = basis.W, basis.Wd, basis.Wdd
    if axis == "x":
        # ||Wdd c||^2 w + ||Wdd c - k (Wd c - v)||^2 = ... ||D c + k S v||^2, D = Wdd - k Wd
        k = cfg.speed_gain
        D = Wdd - k * Wd
    else:
        # ||Wdd c - kp (W c - y) - kv Wd c||^2 = ||D c + kp S y||^2, D = Wdd - kp W - kv Wd
        k = cfg.lateral_position_gain
        D = Wdd - k * W - cfg.lateral_velocity_gain * Wd
    Q = 2.0 * (cfg.smoothness_weight * Wdd.T @ Wdd + D.T @ D)
    L = 2.0 * k * D.T @ S
    return Q, L


def _axis_equalities(basis: Basis, cfg: BehaviourConfig, axis: str) -> np.ndarray:
    rows = [basis.W[0], basis.Wd[0], basis.Wdd[0]]
    if axis == "y" and cfg.terminal_lateral_velocity:
        rows.append(basis.Wd[-1])
    return np.stack(rows)


@functools.lru_cache(maxsize=32)
def qp_matrices(basis_config: BasisConfig = BasisConfig(),
                behaviour_config: BehaviourConfig = BehaviourConfig()) -> QPMatrices:
    basis = make_basis(basis_config)
    cfg = behaviour_config
    n = basis.num_coefficients
    m = cfg.num_segments
    S = segment_matrix(basis.num_samples, m)
    blocks = {}
    for axis in ("x", "y"):
        Q, L = axis_cost(basis, S, cfg, axis)
        A = _axis_equalities(basis, cfg, axis)
        blocks[axis] = (Q, L, A) + equality_qp_maps(Q, A, -L)  # cost 1/2 c^T Q c + c^T L s
    (Qx, Lx, Ax, Px, Bx, nPx, nBx), (Qy, Ly, Ay, Py, By, nPy, nBy) = blocks["x"], blocks["y"]
    z = np.zeros
    Q = np.block([[Qx, z((n, n))], [z((n, n)), Qy]])
    L = np.block([[Lx, z((n, m))], [z((n, m)), Ly]])
    A = np.block([[Ax, z((Ax.shape[0], n))], [z((Ay.shape[0], n)), Ay]])
    P = np.block([[Px, z((n, m))], [z((n, m)), Py]])
    B = np.block([[Bx, z((n, By.shape[1]))], [z((n, Bx.shape[1])), By]])
    nu_P = np.block([[nPx, z((nPx.shape[0], m))], [z((nPy.shape[0], m)), nPy]])
    nu_B = np.block([[nBx, z((nBx.shape[0], nBy.shape[1]))], [z((nBy.shape[0], nBx.shape[1])), nBy]])
    out = QPMatrices(Q=Q, L=L, A=A, num_eq_x=Ax.shape[0], P=P, B=B, nu_P=nu_P, nu_B=nu_B)
    for a in out:
        if isinstance(a, np.ndarray):
            a.setflags(write=False)
    return out


def equality_rhs(ego, terminal_lateral_velocity: bool = True):
    """b for ego = [vx, vy, ax, ay]: x(0)=0, xd(0)=vx, xdd(0)=ax; y(0)=0, yd(0)=vy, ydd(0)=ay, yd(T)=0."""
    ego = jnp.asarray(ego)
    zero = jnp.zeros(ego.shape[:-1], ego.dtype)
    parts = [zero, ego[..., 0], ego[..., 2], zero, ego[..., 1], ego[..., 3]]
    if terminal_lateral_velocity:
        parts.append(zero)
    return jnp.stack(parts, axis=-1)


class BehaviouralQP(eqx.Module):
    """Solver for the behavioural QP. Pure and dtype-preserving; vmap it over inputs."""

    basis_config: BasisConfig = eqx.field(static=True, default=BasisConfig())
    behaviour_config: BehaviourConfig = eqx.field(static=True, default=BehaviourConfig())

    @property
    def matrices(self) -> QPMatrices:
        return qp_matrices(self.basis_config, self.behaviour_config)

    @property
    def num_inputs(self) -> int:
        return self.behaviour_config.num_inputs

    def rhs(self, ego):
        return equality_rhs(ego, self.behaviour_config.terminal_lateral_velocity)

    def solve(self, p, ego):
        """xi* (2n,) for behavioural input p (2m,) and ego state [vx, vy, ax, ay] (4,).

        Broadcasts over leading dimensions of p and ego. dtype follows p.
        """
        p = jnp.asarray(p)
        dtype = p.dtype
        mats = self.matrices
        b = self.rhs(jnp.asarray(ego, dtype))
        P = jnp.asarray(mats.P, dtype)
        B = jnp.asarray(mats.B, dtype)
        return p @ P.T + b @ B.T

    def multipliers(self, p, ego):
        """Equality multipliers nu of the solution (for KKT checks)."""
        p = jnp.asarray(p)
        mats = self.matrices
        b = self.rhs(jnp.asarray(ego, p.dtype))
        return p @ jnp.asarray(mats.nu_P, p.dtype).T + b @ jnp.asarray(mats.nu_B, p.dtype).T
