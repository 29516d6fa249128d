"""MPPI (Williams et al. 2017) with covariance adaptation (as in STORM, Bhardwaj et al. 2022).

It samples trajectories directly, without behavioural inputs or the projection. A sample is
xi = xi_0 + N z, where the columns of N span the null space of the initial-condition
equalities A xi = b (so every sample starts from the ego's state exactly) and xi_0 is a
cruise trajectory at the current speed. z ~ N(mu, Sigma) in those coordinates (m).

Cost of a sample: every constraint is a penalty, evaluated at every time sample and weighted
by exp(-t / discount_time) (normalised), so that a conflict in 2 s counts more than one in 14 s
under the constant-velocity prediction:
    w_speed (xd - v_des)^2 + w_accel |a|^2 + w_collision sum_o max(0, 1 - r_o)
    + w_bounds (speed, acceleration and lane-bound excess)
with r_o the obstacle's normalised ellipse distance (the projection's ellipse).
Each iteration keeps the ``elites`` cheapest samples, weights them by exp(-(c - c_min) / eta)
with eta = temperature x (mean elite cost - c_min), and moves mean and covariance towards the
weighted elite statistics: new = (1 - smoothing) old + smoothing estimate, Sigma + floor I.
The result is the cheaper of the final mean and the best sample seen. The next step starts
from the shifted previous result with the initial covariance.

Parameters (defaults tuned on the CPU preset's four-lane traffic, see docs/driving.md):
samples = the preset batch, iterations = the preset's ``mppi_iterations``; the rest are the
``MPPIConfig`` defaults below.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg

from ..basis import evaluate_axes, make_basis
from ..obstacles import predict_obstacles
from ..config import PlannerConfig, ConfigMixin, unit_field
from ..projection import ProjectionSolver
from ..qp import qp_matrices
from ..scene import Scene
from ..behaviour import constant_behaviour
from .base import MotionPlanner, PlanOutput, StepContext
from .warm_start import shift_plan


@dataclass(frozen=True)
class MPPIConfig(ConfigMixin):
    iterations: int = unit_field(10, "-", "distribution updates per planning step")
    elites: int = unit_field(50, "-", "lowest-cost samples used in each update")
    temperature: float = unit_field(0.3, "-", "eta as a fraction of the elites' cost spread")
    smoothing: float = unit_field(0.6, "-", "weight of the new estimate in the mean/covariance update")
    covariance_floor: float = unit_field(0.01, "m^2", "added to the covariance diagonal after each update")
    init_std_x: float = unit_field(6.0, "m", "initial std of the longitudinal null-space coordinates")
    init_std_y: float = unit_field(2.0, "m", "initial std of the lateral null-space coordinates")
    w_speed: float = unit_field(1.0, "s^2/m^2", "weight of the squared speed error")
    w_accel: float = unit_field(0.1, "s^4/m^2", "weight of the squared acceleration")
    w_collision: float = unit_field(100000.0, "-", "weight of the ellipse penetration depth (1 - r)")
    w_bounds: float = unit_field(1000.0, "s/m", "weight of speed, acceleration and lane-bound violations")
    discount_time: float = unit_field(3.0, "s", "time constant of the exponential weight on future samples")


@functools.lru_cache(maxsize=8)
def _null_space(planner_config: PlannerConfig):
    """(N (2n, d), per-column axis flag (d,): True for x) spanning {xi : A xi = 0}."""
    mats = qp_matrices(planner_config.basis, planner_config.behaviour)
    n = planner_config.basis.num_coefficients
    nx = mats.num_eq_x
    Nx = scipy.linalg.null_space(mats.A[:nx, :n])
    Ny = scipy.linalg.null_space(mats.A[nx:, n:])
    N = np.zeros((2 * n, Nx.shape[1] + Ny.shape[1]))
    N[:n, : Nx.shape[1]] = Nx
    N[n:, Nx.shape[1]:] = Ny
    is_x = np.arange(N.shape[1]) < Nx.shape[1]
    return N, is_x


class _Core(eqx.Module):
    """The jitted part: one planning step of MPPI for a fixed sample count."""

    solver: ProjectionSolver
    cfg: MPPIConfig = eqx.field(static=True)
    samples: int = eqx.field(static=True)
    N: jax.Array
    W: jax.Array
    Wd: jax.Array
    Wdd: jax.Array
    t: jax.Array
    discount: jax.Array
    sigma0: jax.Array

    def cost(self, xi, scene: Scene):
        """(cost (S,), discounted constraint penalty (S,)) of samples xi (S, 2n)."""
        cfg, proj = self.cfg, self.solver.config
        x, y = evaluate_axes(xi, self.W)
        xd, yd = evaluate_axes(xi, self.Wd)
        xdd, ydd = evaluate_axes(xi, self.Wdd)
        t = self.t
        w = self.discount / jnp.sum(self.discount)  # (num,) sums to 1
        # obstacles: penetration depth 1 - r of the normalised ellipse distance, at every sample
        ox, oy = predict_obstacles(scene.obstacles, t)  # (K, num)
        dx = (x[:, None, :] - ox[None]) / proj.problem.ellipse_a
        dy = (y[:, None, :] - oy[None]) / proj.problem.ellipse_b
        r = jnp.sqrt(dx * dx + dy * dy + 1e-12)
        collision = jnp.sum(scene.mask[None, :, None] * jnp.maximum(1.0 - r, 0.0), axis=1)  # (S, num)
        speed = jnp.sqrt(xd * xd + yd * yd + 1e-12)
        accel = jnp.sqrt(xdd * xdd + ydd * ydd + 1e-12)
        bounds = (jnp.maximum(speed - proj.problem.v_max, 0.0) + jnp.maximum(proj.problem.v_min - speed, 0.0)
                  + jnp.maximum(accel - proj.problem.a_max, 0.0)
                  + jnp.maximum(y - scene.lanes[1], 0.0) + jnp.maximum(scene.lanes[0] - y, 0.0))
        penalty = (cfg.w_collision * collision + cfg.w_bounds * bounds) @ w
        tracking = cfg.w_speed * ((xd - scene.v_des) ** 2) @ w + cfg.w_accel * (xdd * xdd + ydd * ydd) @ w
        return tracking + penalty, penalty

    def __call__(self, key, base, mu0, scene: Scene):
        cfg = self.cfg
        d = self.N.shape[1]
        k = min(cfg.elites, self.samples)
        dtype = base.dtype

        def body(carry, key_i):
            mu, sigma, best_z, best_c = carry
            chol = jnp.linalg.cholesky(sigma + 1e-9 * jnp.eye(d, dtype=dtype))
            z = mu + jax.random.normal(key_i, (self.samples, d), dtype) @ chol.T
            xi = base + z @ self.N.T
            c, _ = self.cost(xi, scene)
            i_best = jnp.argmin(c)
            better = c[i_best] < best_c
            best_z = jnp.where(better, z[i_best], best_z)
            best_c = jnp.where(better, c[i_best], best_c)
            neg, idx = jax.lax.top_k(-c, k)
            ce, ze = -neg, z[idx]
            eta = cfg.temperature * (jnp.mean(ce) - ce[0]) + 1e-9
            w = jax.nn.softmax(-(ce - ce[0]) / eta)
            mu_hat = w @ ze
            dz = ze - mu_hat
            sigma_hat = (w[:, None] * dz).T @ dz
            mu = (1 - cfg.smoothing) * mu + cfg.smoothing * mu_hat
            sigma = (1 - cfg.smoothing) * sigma + cfg.smoothing * sigma_hat + cfg.covariance_floor * jnp.eye(d, dtype=dtype)
            return (mu, sigma, best_z, best_c), None

        keys = jax.random.split(key, cfg.iterations)
        init = (mu0, self.sigma0.astype(dtype), mu0, jnp.asarray(jnp.inf, dtype))
        (mu, _, best_z, best_c), _ = jax.lax.scan(body, init, keys)
        candidates = jnp.stack([mu, best_z])
        xi = base + candidates @ self.N.T
        c, _ = self.cost(xi, scene)
        i = jnp.argmin(c)
        return xi[i], self.solver.residuals(xi[i], scene).total, xi


@eqx.filter_jit
def _run(core: _Core, key, base, mu0, scene):
    return core(key, base, mu0, scene)


class MPPIPlanner(MotionPlanner):
    name = "mppi"

    def __init__(self, config: PlannerConfig, batch: int, *, dtype: str = "float32",
                 mppi: MPPIConfig = MPPIConfig()) -> None:
        super().__init__(config, batch, dtype=dtype)
        self.mppi = mppi
        N, is_x = _null_space(config)
        std = np.where(is_x, mppi.init_std_x, mppi.init_std_y)
        basis = make_basis(config.basis)
        solver = ProjectionSolver(config.projection, config.basis, config.behaviour)
        as_ = functools.partial(jnp.asarray, dtype=self.dtype)
        self._core = _Core(solver=solver, cfg=mppi, samples=self.batch, N=as_(N), W=as_(basis.W),
                           Wd=as_(basis.Wd), Wdd=as_(basis.Wdd), t=as_(basis.t),
                           discount=as_(np.exp(-basis.t / mppi.discount_time)),
                           sigma0=jnp.asarray(np.diag(std**2), self.dtype))
        self._N = N
        self._previous: np.ndarray | None = None

    def reset(self, seed: int) -> None:
        super().reset(seed)
        self._previous = None

    def plan(self, scene: Scene, context: StepContext) -> PlanOutput:
        ego = np.asarray(scene.ego, dtype=np.float64)
        speed = float(np.hypot(ego[0], ego[1]))
        cruise = constant_behaviour([speed], [0.0], self.config.behaviour.num_segments)
        qp = self._core.solver.qp
        base = np.asarray(qp.solve(cruise, ego))[0]
        if self._previous is not None:
            warm = shift_plan(self._previous, context.dt, context.displacement, ego,
                              self.config.basis, self.config.behaviour)
            mu0 = self._N.T @ (warm - base)
        else:
            mu0 = np.zeros(self._N.shape[1])
        key = jax.random.fold_in(jax.random.PRNGKey(self.seed), context.step)
        xi, res, candidates = jax.device_get(_run(
            self._core, key, jnp.asarray(base, self.dtype), jnp.asarray(mu0, self.dtype),
            Scene(*(jnp.asarray(a, self.dtype) for a in scene))))
        xi = np.asarray(xi, dtype=np.float64)
        if not np.all(np.isfinite(xi)):
            raise FloatingPointError("mppi: non-finite trajectory")
        self._previous = xi
        return PlanOutput(xi=xi, candidates=np.asarray(candidates, np.float64), residual=float(res), info={})

    def describe(self) -> dict[str, Any]:
        return super().describe() | {"mppi": self.mppi.to_dict(), "iterations": self.mppi.iterations}
