"""The ADMM solver's state and results: duals, the packed loop carry, the state to
continue from, and what ``run`` and ``solve`` return."""

from __future__ import annotations

import enum
from typing import NamedTuple

import jax

from .problem import Residuals


class Duals(NamedTuple):
    """Unscaled ADMM duals y, one per constraint row (units: penalty x the row's unit).

    obstacle_x, obstacle_y (K, num): per obstacle slot; velocity_x/_y, acceleration_x/_y
    (num,); lane (num,) for lower <= y <= upper (positive pushes down, negative up).
    The loop carries them packed (``_Carry``); this is the form users see and pass back.
    """

    obstacle_x: jax.Array
    obstacle_y: jax.Array
    velocity_x: jax.Array
    velocity_y: jax.Array
    acceleration_x: jax.Array
    acceleration_y: jax.Array
    lane: jax.Array


class _Carry(NamedTuple):
    """The duals as the loop carries them (``iteration.pack`` / ``iteration.unpack``).

    obstacle (K, num) complex: the obstacle duals scaled to the ellipse's normalised
      coordinates, u + i v with y_x = rho_x(s) a u and y_y = rho_y(s) b v at the penalty
      factor s = ``scale`` of the iteration that made them; one complex array, so the
      B x K x N pass is a single fused loop that reads and writes each dual once;
    rows (x, y), each (3 num,): the other duals in the row order of F xi ([lane |
      velocity | acceleration]; the lane duals are y-only, their x part is 0), two arrays
      so that their pass reads F xi and writes them, and their pull F^T y is two products,
      with no reshuffle;
    pull (2, n) = F^T y, the duals' pull in coefficient space, carried so that the xi-step
      never re-reads the previous duals (and XLA updates them in place);
    scale () the penalty factor s that ``obstacle`` refers to.
    """

    obstacle: jax.Array
    rows: tuple[jax.Array, jax.Array]
    pull: jax.Array
    scale: jax.Array


class SolverState(NamedTuple):
    """The iteration's full state: continue a run exactly from it (``run(..., state=)``).

    xi (2n,) the iterate; dual the ADMM duals; iteration () int32 iterations done; ramp ()
    int32 iterations over which the penalty factor grows (fixed at ``init``).
    """

    xi: jax.Array
    dual: Duals
    iteration: jax.Array
    ramp: jax.Array


class ProjectionState(NamedTuple):
    """Result of ``run``.

    xi: (2n,) coefficients [c_x, c_y] of the returned iterate;
    lam: (2n,) coefficient-space multipliers -F^T y (warm start for a next run);
    history: Residuals with fields (N + 1,): entry k is the constraint violation
      ||F xi_k - Pi_C(F xi_k)|| of iterate k per constraint type (0 = the start, e.g. the QP
      output; N = the returned xi); with ``ExecutionConfig.history=False`` only the last
      entry, fields (1,). Entries before the last sum the obstacle term in the loop's order
      (``problem.violation(..., slots_first=True)``), so they may differ from
      ``ProjectionSolver.residuals`` of that iterate by the rounding of a sum (relative
      ~1e-7 in float32); the last entry is computed as ``residuals`` computes it;
    dual: the ADMM duals (exact warm start);
    state: the SolverState to continue from.
    """

    xi: jax.Array
    lam: jax.Array
    history: Residuals
    dual: Duals
    state: SolverState

    @property
    def iterations(self) -> int:
        """Iterations recorded in ``history`` (0 without history; ``state.iteration`` counts)."""
        return self.history.obstacle.shape[-1] - 1

    @property
    def residual(self) -> Residuals:
        """Constraint violation of the returned iterate."""
        return Residuals(*(h[..., -1] for h in self.history))


class SolveStatus(enum.IntEnum):
    """Per-sample outcome of ``ProjectionSolver.solve``."""

    CONVERGED = 0  # violation <= tol and relative step <= step_tol
    ITERATION_LIMIT = 1  # max_iterations reached first
    STALLED = 2  # the penalty ramp is over, the step is ~0, and the violation is still > tol


class SolveResult(NamedTuple):
    """Result of ``solve``: xi, lam, dual as in ProjectionState; residual (Residuals of xi);
    iterations () int32 used; status () int32 (SolveStatus); step () relative size of the
    last step ||xi_k - xi_{k-1}|| / max(1, ||xi_k||); polished () bool, whether xi comes
    from ``polish`` (``solve(..., polish=True)``)."""

    xi: jax.Array
    lam: jax.Array
    dual: Duals
    residual: Residuals
    iterations: jax.Array
    status: jax.Array
    step: jax.Array
    polished: jax.Array | bool = False
