"""Meta-cost and selection among projected samples (paper eq. 5).

c_m(xi) = c_res(xi) + w ||Wd c_x - v_des||. Two rules (``SelectionConfig.rule``):

- ``safe`` (the default): a plan known to violate a constraint is never chosen while a feasible
  one (c_res <= ``feasible_residual``) is at hand; among the feasible samples (those keeping the
  headway first, and among them those keeping the clearance, when any does) the meta-cost
  decides. With none feasible, the sample whose first predicted contact with a car comes latest
  wins (ties: the lower c_res), so speed can never offset a collision.
- ``meta-cost`` (the published rule): among the ``top_k`` lowest residuals and every feasible
  sample, the lowest meta-cost. The feasible samples matter when many are feasible: top-k alone
  would break the tie at residual 0 by sample index (for a grid, the slowest speeds).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .basis import evaluate_axes, make_basis
from .config import BasisConfig, SelectionConfig
from .safety import danger, headway_kept


class Selection(NamedTuple):
    index: jax.Array  # () chosen sample
    top: jax.Array  # (k,) lowest-residual samples, best residual first
    cost: jax.Array  # (B,) what the rule minimised (+inf: not a candidate)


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
           basis_config: BasisConfig = BasisConfig(), scene=None) -> Selection:
    """Choose one of B samples xi (B, 2n) with residuals (B,) by ``config.rule``. jit/vmap-friendly.

    ``safe`` (needs ``scene``): the feasible sample of lowest meta-cost when there is one (those
    that keep ``config.headway`` to the cars ahead first, when any does, and among them those
    that keep ``config.clearance`` to every car over the first 2 s); otherwise the sample whose first predicted contact (``safety.danger``) comes latest; among
    equal ones, the lowest residual when none makes contact, else the largest clearance over
    the first 2 s, then the lowest residual. ``meta-cost``: the lowest meta-cost among the
    top-k residuals and the feasible samples."""
    k = min(config.top_k, xi.shape[0])
    _, top = jax.lax.top_k(-residual_total, k)
    cost_all = meta_cost(xi, residual_total, v_des, config, basis_config)
    feasible = residual_total <= config.feasible_residual
    if config.rule == "safe":
        if scene is None:
            raise ValueError("SelectionConfig(rule='safe') needs the scene")
        contact, near = dangers(xi, scene, config, basis_config)
        finite = jnp.isfinite(residual_total)
        contact = jnp.where(finite, contact, -jnp.inf)  # a NaN sample is never chosen
        latest = contact >= jnp.max(contact)
        # no contact at all: the lowest residual; a contact: the largest near clearance, then residual
        tie = jnp.where(jnp.isinf(jnp.max(contact)), 0.0, -near)
        tie = jnp.where(latest, tie, jnp.inf)
        closest = tie <= jnp.min(tie)
        fallback = jnp.where(closest & finite, residual_total, jnp.inf)
        if config.headway > 0:  # among the feasible samples, those that keep the headway first
            kept = feasible & headways(xi, scene, config, basis_config)
            feasible = jnp.where(jnp.any(kept), kept, feasible)
        if config.clearance > 0:  # and among those, the ones that keep the clearance
            clear = feasible & (near >= config.clearance)
            feasible = jnp.where(jnp.any(clear), clear, feasible)
        cost = jnp.where(jnp.any(feasible), jnp.where(feasible, cost_all, jnp.inf), fallback)
        return Selection(index=jnp.argmin(cost), top=top, cost=cost)
    in_top = jnp.zeros(xi.shape[0], bool).at[top].set(True) | feasible
    cost = jnp.where(in_top, cost_all, jnp.inf)
    return Selection(index=jnp.argmin(cost), top=top, cost=cost)


def headways(xi, scene, config: SelectionConfig = SelectionConfig(), basis_config: BasisConfig = BasisConfig()):
    """(B,) whether samples xi (B, 2n) keep ``config.headway`` to the cars ahead of ``scene``
    (``safety.headway_kept``)."""
    basis = make_basis(basis_config)
    x, y = evaluate_axes(xi, jnp.asarray(basis.W, xi.dtype))
    vx, _ = evaluate_axes(xi, jnp.asarray(basis.Wd, xi.dtype))
    t = jnp.asarray(basis.t, xi.dtype)
    return headway_kept(x, y, vx, t, jnp.asarray(scene.obstacles, xi.dtype), jnp.asarray(scene.mask), config)


def dangers(xi, scene, config: SelectionConfig = SelectionConfig(), basis_config: BasisConfig = BasisConfig()):
    """((B,) first predicted contact time s (+inf: never), (B,) least clearance m over the first
    2 s) of samples xi (B, 2n) against the cars of ``scene`` (``safety.danger``)."""
    basis = make_basis(basis_config)
    x, y = evaluate_axes(xi, jnp.asarray(basis.W, xi.dtype))
    t = jnp.asarray(basis.t, xi.dtype)
    return danger(x, y, t, jnp.asarray(scene.obstacles, xi.dtype), jnp.asarray(scene.mask), config)
