"""The ADMM projection solver: the one implementation shared by every planner and by training.

Solves, for one problem (``jax.vmap`` it, or use ``project_batch``),

    minimize 1/2 ||xi - xi*||^2   s.t.  A xi = b,  collision ellipses,  speed and
                                        acceleration norm bounds,  lane bounds

in the paper's reformulation ``F xi = e, e in C`` (F = [W; Wd; Wdd] per constraint block,
C the product of the constraint sets, whose projections are closed form: constraints.py)
by ADMM with *unscaled* duals y (one per constraint row) and a penalty that grows:

    z_k      = F xi_k + y_k / rho_k            (per row; rho_k = s_k * rho_row)
    e_k      = Pi_C(z_k)                        (closed form, in the row's metric)
    y_{k+1}  = rho_k (z_k - e_k)
    xi_{k+1} = argmin w/2 ||xi - xi*||^2 + 1/2 ||F xi - e_k + y_{k+1} / rho_k||^2_rho  s.t. A xi = b

**Metric consistency.** The obstacle step moves a point radially to the ellipse
boundary in the normalised coordinates (dx / a, dy / b): that is the exact projection onto
the ellipse's exterior in the metric diag(1/a^2, 1/b^2), not in the Euclidean one. ADMM's
fixed points are KKT points only when the penalty uses the same metric as the projection,
so the obstacle rows are penalised with rho_o * b/a on x and rho_o * a/b on y (the ratio is
b^2/a^2 = (1/a^2)/(1/b^2); the geometric mean keeps rho_o's scale). At a fixed point,
F xi = e and y = rho (z - e) with z - e along (e_x - c_x, e_y - c_y) in normalised
coordinates, so the weighted dual (y_x, y_y) is parallel to ((e_x - c_x)/a^2,
(e_y - c_y)/b^2): the ellipse's outward normal. Then w (xi - xi*) + F^T y + A^T nu = 0 is the
KKT stationarity of the projection with multipliers mu >= 0 on the active ellipse rows.
With a Euclidean penalty the dual pointed along (p - c) instead, and feasible points
that are not optimal were fixed points (measured: 5 % above Ipopt after 100,000 iterations).

**Penalty continuation.** One factor s_k scales every row's penalty; it grows
geometrically from ``rho_growth[0]`` to ``rho_growth[1]`` over the run (the ramp), then
stays. Low penalties first let the iterate find a good side of each obstacle, high ones
then drive the violation to zero (docs/convergence.md has the suite numbers). Because the
duals are unscaled, changing s costs nothing.

**The xi-step as a matrix product for any s.** With N an orthonormal basis of null(A) and
G the penalty Gram matrix for the active obstacle count (x and y decouple), the reduced
Hessian is N^T (w I + s G) N = V diag(w + s lambda) V^T with V, lambda from one float64
eigendecomposition of N^T G N per count. The step in correction form is

    xi_{k+1} = xi_k - NV diag(1 / (w + s lambda)) (NV^T g_k + s P r_k) + A^+ r_k,

    g_k = w (xi_k - xi*) + F^T (2 y_{k+1} - y_k),   r_k = b - A xi_k,   P = V^T N^T G A^+,

so float32 only multiplies small corrections by well-conditioned (orthogonal) factors.
The coefficient-space multiplier ``lam = -F^T y`` (2n,) is returned and accepted as a warm
start (lifted to duals by a least-squares map), as the learned planners need; ``dual`` is
the exact state.

The loop's layout (the packed duals) is ``iteration``'s.

Two modes of one iteration: ``run`` (a fixed number of iterations, ``lax.scan``: planners
and training; jit, vmap, grad, checkpointing) and ``solve`` (``lax.while_loop`` until the
violation and the step fall below tolerances, with the iterations used and a status).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from ..config import BasisConfig, BehaviourConfig, ProjectionConfig
from ..qp import BehaviouralQP
from ..scene import Scene
from ..tolerances import tolerances_for
from . import problem
from .iteration import _scan, iterate, lift, pack, unpack
from .polish import POLISH_STARTS, _start_iterations
from .polish import polish as _polish
from .problem import ProjectionMatrices, Residuals, as_floating, blocks, build_problem, projection_matrices, violation
from .state import Duals, ProjectionState, SolveResult, SolverState, SolveStatus


def check_warm_start(state, lam0, xi0, dual0) -> None:
    """Raise ValueError when ``state`` comes with ``lam0``, ``xi0`` or ``dual0``: a state
    holds its own iterate and duals, so the others would be ignored."""
    if state is not None:
        given = [name for name, v in (("lam0", lam0), ("xi0", xi0), ("dual0", dual0)) if v is not None]
        if given:
            raise ValueError(f"state= continues a run from its own iterate and duals; do not pass "
                             f"{', '.join(given)} with it")


class ProjectionSolver(eqx.Module):
    """Hyperparameters of the projection; all numerics are pure functions of these.

    ``init`` / ``step`` / ``run`` / ``solve`` act on one problem; ``jax.vmap`` them (or use
    ``project_batch``) for many. Inputs keep their dtype (float32 or float64); jit, vmap
    and grad compose.
    """

    config: ProjectionConfig = eqx.field(static=True, default=ProjectionConfig())
    basis_config: BasisConfig = eqx.field(static=True, default=BasisConfig())
    behaviour_config: BehaviourConfig = eqx.field(static=True, default=BehaviourConfig())

    @property
    def matrices(self) -> ProjectionMatrices:
        return projection_matrices(self.basis_config, self.behaviour_config, self.config)

    @property
    def qp(self) -> BehaviouralQP:
        return BehaviouralQP(self.basis_config, self.behaviour_config)

    @property
    def num_coefficients(self) -> int:
        return self.basis_config.num_coefficients

    def penalty_factor(self, iteration, ramp, dtype=jnp.float32):
        """s_k: geometric from rho_growth[0] at k = 0 to rho_growth[1] at k >= ramp."""
        s0, s1 = (float(v) for v in self.config.admm.rho_growth)
        if s0 == s1:
            return jnp.asarray(s0, dtype)
        frac = jnp.clip(jnp.asarray(iteration, dtype) / jnp.maximum(jnp.asarray(ramp, dtype), 1.0), 0.0, 1.0)
        return jnp.asarray(s0, dtype) * jnp.asarray(s1 / s0, dtype) ** frac

    def zero_duals(self, dtype=jnp.float32) -> Duals:
        K, num = self.config.problem.max_obstacles, self.basis_config.num_samples
        return Duals(jnp.zeros((K, num), dtype), jnp.zeros((K, num), dtype),
                     *(jnp.zeros(num, dtype) for _ in range(5)))

    def residuals(self, xi, scene: Scene) -> Residuals:
        """Constraint violation norms of coefficients xi (2n,) in a scene (no iteration)."""
        return problem.residuals(self, xi, scene)

    def init(self, xi_star, scene: Scene, *, xi0=None, dual0: Duals | None = None, lam0=None,
             ramp: int | None = None) -> SolverState:
        """Starting state for anchor xi* (2n,): iterate ``xi0`` (default xi*); duals from
        ``dual0`` (exact) or ``lam0`` (2n,) coefficient-space multipliers (lifted), else 0.
        ``ramp``: iterations over which the penalty grows (default ``config.admm.iterations``)."""
        xi_star = as_floating(xi_star)
        dtype = xi_star.dtype
        n = self.num_coefficients
        prob = build_problem(self, xi_star, scene)
        c0 = prob.anchor if xi0 is None else jnp.asarray(xi0, dtype).reshape(2, n)
        if dual0 is not None:
            y0 = Duals(*(jnp.asarray(a, dtype) for a in dual0))
        elif lam0 is not None:
            y0 = lift(self, jnp.asarray(lam0, dtype).reshape(2, n), prob, dtype)
        else:
            # derived from c0 (not fresh constants) so that the carry has the same type as
            # the scan's output under shard_map, where the batch axis is "varying"
            y0 = jax.tree_util.tree_map(lambda a: a + jnp.zeros_like(c0[0, 0]), self.zero_duals(dtype))
        ramp = self.config.admm.iterations if ramp is None else int(ramp)
        zero = jnp.zeros((), jnp.int32) + jnp.zeros_like(c0[0, 0]).astype(jnp.int32)
        return SolverState(xi=c0.reshape(-1), dual=y0, iteration=zero, ramp=zero + ramp)

    def step(self, xi_star, scene: Scene, state: SolverState) -> SolverState:
        """One iteration from ``state`` (pure; the problem data are rebuilt from xi*, scene)."""
        xi_star = as_floating(xi_star)
        prob = build_problem(self, xi_star, scene)
        s = self.penalty_factor(state.iteration, state.ramp, xi_star.dtype)
        c, y, _ = iterate(self, prob, state.xi.reshape(2, -1), pack(self, state.dual, prob, s), s)
        return SolverState(c.reshape(-1), unpack(self, y), state.iteration + 1, state.ramp)

    def run(self, xi_star, scene: Scene, *, lam0=None, xi0=None, iterations: int | None = None,
            dual0: Duals | None = None, state: SolverState | None = None,
            ramp: int | None = None) -> ProjectionState:
        """Project anchor xi* (2n,) in ``scene`` for a fixed number of iterations.

        Warm starts: ``xi0`` (2n,) initial iterate (default xi*); ``dual0`` exact duals from
        a previous state; or ``lam0`` (2n,) coefficient-space multipliers, lifted to duals;
        or ``state`` (a SolverState) to continue a run exactly, penalty ramp included (not
        with the others: ValueError).
        ``iterations`` overrides the config (it is static: a new value recompiles); without
        ``state`` the penalty ramp spans these iterations, or ``ramp`` (static) iterations
        when given (a run that another continues, as the planner's batch restarts do).
        """
        check_warm_start(state, lam0, xi0, dual0)
        xi_star = as_floating(xi_star)
        dtype = xi_star.dtype
        num_iter = self.config.admm.iterations if iterations is None else int(iterations)
        if state is None:
            state = self.init(xi_star, scene, xi0=xi0, dual0=dual0, lam0=lam0,
                              ramp=num_iter if ramp is None else int(ramp))
        prob = build_problem(self, xi_star, scene)

        record = self.config.execution.history

        def body(carry, _):
            c, y, k = carry
            s = self.penalty_factor(k, state.ramp, dtype)
            c1, y1, norms = iterate(self, prob, c, y, s)
            # without history the norms are unused and the scan drops their computation
            return (c1, y1, k + 1), (norms if record else None)

        c0 = state.xi.reshape(2, -1).astype(dtype)
        s0 = self.penalty_factor(state.iteration, state.ramp, dtype)
        (c, yc, k), hist = _scan(body, (c0, pack(self, state.dual, prob, s0), state.iteration), num_iter,
                                 self.config.execution.checkpoint)
        y = unpack(self, yc)
        _, _, pos, vel, acc = blocks(self, c)
        final = violation(self, pos, vel, acc, prob)
        if record:
            history = Residuals(*(jnp.concatenate([h, f[None]]) for h, f in zip(hist, final)))
        else:
            history = Residuals(*(f[None] for f in final))
        lam = -yc.pull
        out = SolverState(c.reshape(-1), y, k, state.ramp)
        return ProjectionState(xi=out.xi, lam=lam.reshape(-1), history=history, dual=y, state=out)

    def solve(self, xi_star, scene: Scene, *, tol: float | None = None, step_tol: float | None = None,
              max_iterations: int | None = None, xi0=None, dual0: Duals | None = None,
              lam0=None, polish: bool = False) -> SolveResult:
        """Iterate until the violation c_res <= ``tol`` and the relative step <= ``step_tol``
        (defaults: diffproj.tolerances for the dtype), or ``max_iterations`` (default
        3 x config.admm.iterations). The penalty ramp spans ``config.admm.iterations``. Under vmap
        every sample stops on its own (finished samples are frozen). With ``polish``, the
        answer is then refined by ``polish.polish`` (float64 recommended); the status becomes
        CONVERGED when the polished answer meets ``tol``. ``dual`` and ``lam`` stay those
        of the ADMM iterate."""
        xi_star = as_floating(xi_star)
        dtype = xi_star.dtype
        tols = tolerances_for(dtype)
        tol = tols.projection_residual if tol is None else float(tol)
        step_tol = tols.projection_step if step_tol is None else float(step_tol)
        max_iterations = 3 * max(self.config.admm.iterations, 1) if max_iterations is None else int(max_iterations)
        init = self.init(xi_star, scene, xi0=xi0, dual0=dual0, lam0=lam0)
        prob = build_problem(self, xi_star, scene)
        c0 = init.xi.reshape(2, -1)
        big = jnp.asarray(jnp.inf, dtype)

        # ADMM iterates kept as extra polish starts (POLISH_STARTS before the ramp's end)
        cuts = jnp.asarray([i for i in _start_iterations(self.config.admm.iterations, POLISH_STARTS)
                            if i < self.config.admm.iterations] if polish else [], jnp.int32)

        def cond(carry):
            _, _, k, _, status, _ = carry
            return (status < 0) & (k < max_iterations)

        def body(carry):
            c, y, k, _, _, snaps = carry
            s = self.penalty_factor(k, init.ramp, dtype)
            c1, y1, _ = iterate(self, prob, c, y, s)
            snaps = jnp.where((k + 1 == cuts)[:, None, None], c1[None], snaps)
            _, _, pos, vel, acc = blocks(self, c1)
            viol = violation(self, pos, vel, acc, prob).total
            step = jnp.linalg.norm(c1 - c) / jnp.maximum(1.0, jnp.linalg.norm(c1))
            done = (viol <= tol) & (step <= step_tol)
            stalled = (k + 1 >= init.ramp) & (step <= 1e-3 * step_tol) & (viol > tol)
            status = jnp.where(done, int(SolveStatus.CONVERGED),
                               jnp.where(stalled, int(SolveStatus.STALLED), -1)).astype(jnp.int32)
            return c1, y1, k + 1, step, status, snaps

        s0 = self.penalty_factor(init.iteration, init.ramp, dtype)
        snaps0 = jnp.zeros((cuts.shape[0],) + c0.shape, dtype) + c0[None]
        carry0 = (c0, pack(self, init.dual, prob, s0), init.iteration, big,
                  jnp.full((), -1, jnp.int32) + init.iteration * 0, snaps0)
        c, yc, k, step, status, snaps = jax.lax.while_loop(cond, body, carry0)
        y = unpack(self, yc)
        status = jnp.where(status < 0, int(SolveStatus.ITERATION_LIMIT), status).astype(jnp.int32)
        _, _, pos, vel, acc = blocks(self, c)
        lam_out = -yc.pull
        residual = violation(self, pos, vel, acc, prob)
        xi_out, polished = c.reshape(-1), jnp.asarray(False)
        if polish:
            # starts taken at the earlier checkpoints, or the final iterate where the loop
            # ended before one
            taken = (k >= cuts)[:, None]
            starts = jnp.concatenate([jnp.where(taken, snaps.reshape(len(cuts), -1), xi_out[None]), xi_out[None]])
            refined = _polish(self, xi_star, scene, starts, tol=tol)
            xi_out, residual, polished = refined.xi, refined.residual, refined.polished
            status = jnp.where(residual.total <= tol, int(SolveStatus.CONVERGED), status).astype(jnp.int32)
        return SolveResult(xi=xi_out, lam=lam_out.reshape(-1), dual=y, residual=residual, iterations=k,
                           status=status, step=step, polished=polished)
