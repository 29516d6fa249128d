"""Meta-cost and selection among projected samples (paper eq. 5).

c_m(xi) = c_res(xi) + w ||Wd c_x - v_des||: among the ``top_k`` samples with the lowest
constraint residual, and every sample whose residual is at most ``feasible_residual``, pick
the one with the lowest meta-cost. The second set matters when many samples are feasible:
top-k alone would break the tie at residual 0 by sample index (for a grid, the slowest
speeds), not by the meta-cost.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .basis import evaluate_axes, make_basis
from .config import BasisConfig, SelectionConfig


class Selection(NamedTuple):
    index: jax.Array  # () chosen sample
    top: jax.Array  # (k,) lowest-residual samples, best residual first
    cost: jax.Array  # (B,) meta-cost; +inf outside the top-k


def speed_deviation(xi, v_des, basis_config: BasisConfig = BasisConfig()):
    """||xd(t) - v_des||_2 over the samples, for xi (..., 2n); m/s."""
    xi = jnp.asarray(xi)
    xd, _ = evaluate_axes(xi, jnp.asarray(make_basis(basis_config).Wd, xi.dtype))
    dev = xd - jnp.asarray(v_des, xi.dtype)[..., None]
    return jnp.sqrt(jnp.sum(dev * dev, axis=-1))


def meta_cost(xi, residual_total, v_des, config: SelectionConfig = SelectionConfig(),
              basis_config: BasisConfig = BasisConfig()):
    """c_res + speed_weight * ||xd - v_des|| per sample."""
    return residual_total + config.speed_weight * speed_deviation(xi, v_des, basis_config)


def select(xi, residual_total, v_des, config: SelectionConfig = SelectionConfig(),
           basis_config: BasisConfig = BasisConfig()) -> Selection:
    """Choose one of B samples xi (B, 2n) with residuals (B,). jit/vmap-friendly."""
    k = min(config.top_k, xi.shape[0])
    _, top = jax.lax.top_k(-residual_total, k)
    cost_all = meta_cost(xi, residual_total, v_des, config, basis_config)
    in_top = jnp.zeros(xi.shape[0], bool).at[top].set(True)
    in_top = in_top | (residual_total <= config.feasible_residual)
    cost = jnp.where(in_top, cost_all, jnp.inf)
    return Selection(index=jnp.argmin(cost), top=top, cost=cost)
