"""Batch restarts: infeasible samples continue from a feasible sample of the same batch.

Every sample of a planning step projects onto the *same* feasible set (one scene), from its
own anchor xi*. Many anchors drive through another car, and from there a local method,
the ADMM or Ipopt alike, ends in an infeasible stationary point (docs/convergence.md). A
sample that is feasible part-way through the run shows where the feasible set is. So at
that point every sample whose violation c_res is still above ``RestartConfig.above``
(stalled, not converging) takes over the whole solver state (iterate, duals, penalty) of
the feasible sample whose anchor is nearest to its own, and the remaining iterations pull
it towards its own anchor from there. Its answer is then a point of the feasible set near its anchor (a local
solution of its own projection problem from another start), not a copy of the donor's.

Samples at or below ``above`` keep their state, so a batch with no stalled sample, or
with no feasible one, is projected exactly as without restarts. The choice of donor is
discrete, so gradients do not flow through it (training projects each sample on its own).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .config import RestartConfig
from .projection import SolverState


def restart_states(state: SolverState, residual, xi_star, config: RestartConfig = RestartConfig()):
    """(state', restarted) for a batch: ``state`` batched SolverState, ``residual`` (B,) c_res
    of its iterates, ``xi_star`` (B, 2n) the anchors. Donors are the ``config.donors``
    lowest-residual samples with c_res <= ``config.residual``; each sample with c_res above
    ``config.above`` (or NaN) takes the state of the donor whose anchor is nearest
    (Euclidean, in coefficients). ``restarted`` (B,) bool."""
    residual = jnp.asarray(residual)
    batch = residual.shape[0]
    k = min(config.donors, batch)
    neg, idx = jax.lax.top_k(-jnp.where(jnp.isnan(residual), jnp.inf, residual), k)
    usable = -neg <= config.residual  # (k,) the candidates that are feasible
    candidates = xi_star[idx]  # (k, 2n)
    dist = (jnp.sum(xi_star * xi_star, axis=1)[:, None] + jnp.sum(candidates * candidates, axis=1)[None]
            - 2.0 * xi_star @ candidates.T)
    choice = jnp.argmin(jnp.where(usable[None], dist, jnp.inf), axis=1)  # (B,) into the candidates
    restarted = ~(residual <= config.above) & jnp.any(usable)
    # only the k candidates' states are gathered (when the batch is split across devices,
    # that is what crosses between them), then each sample picks from those
    candidate_states = jax.tree_util.tree_map(lambda a: a[idx], state)

    def pick(a, c):
        return jnp.where(restarted.reshape((batch,) + (1,) * (a.ndim - 1)), c[choice], a)

    return jax.tree_util.tree_map(pick, state, candidate_states), restarted
