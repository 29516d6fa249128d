"""Finite-difference checks of JAX gradients, and the training losses they are applied to.

All checks are meant for float64 (enable it with ``jax.enable_x64(True)`` or
``jax.config.update("jax_enable_x64", True)``): central differences have a truncation error
O(h^2) and a rounding error O(ulp(f) / h), which in float32 swamps anything useful.
``richardson=True`` combines the steps h and h/2 as (4 D(h/2) - D(h)) / 3, cancelling the
h^2 term, and reports the *spread* |D(h) - D(h/2)|: a spread that is not small means f is
not smooth at the scale of the step (a kink between the stencil points, or a map so
sensitive that no step resolves it); the comparison is then meaningless, not failed.

Errors are *relative*, in a form that stays meaningful when some components are ~0:

* component-wise: ``|g_i - d_i| / max(||g||_inf, ||d||_inf, atol)`` (relative to the
  largest component, not to the component itself);
* norm-wise: ``||g - d||_2 / max(||g||_2, ||d||_2, atol)``;
* per unit direction v: ``|g.v - d_v| / max(||g||_2, |d_v|, atol)`` (relative to the
  largest directional derivative there is, so that directions nearly orthogonal to g,
  where g.v is small and d_v is mostly rounding, do not dominate).

The losses checked are the training losses themselves, imported from
``diffproj.learn.losses`` (re-exported here): they take behavioural inputs p (2m,) =
[v_1..v_m (m/s), y_1..y_m (m)] and projection multipliers lam0 (2n,), clip p to its ranges,
run the behavioural QP and the unrolled projection, and return a scalar.
"""

from __future__ import annotations

import functools
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from diffproj.basis import evaluate_axes, make_basis
from diffproj.learn import losses
from diffproj.learn.losses import (cvae_loss, mlp_loss, reconstruction_loss, residual_sum, residual_sum_loss,
                                   trajectory_positions)
from diffproj.obstacles import predict_obstacles
from diffproj.projection import ProjectionSolver
from diffproj.scene import Scene

__all__ = ["check_gradient", "compare_gradients", "compiled_value_and_grad", "directional_check",
           "finite_difference_gradient", "random_directions", "DirectionalCheck", "GradCheckResult",
           "cvae_loss", "mlp_loss", "reconstruction_loss", "residual_sum", "residual_sum_loss",
           "trajectory_positions", "project_behaviour", "iterates", "kink_margin"]

# ------------------------------------------------------------------------------------------
# finite differences


def _steps(x: np.ndarray, eps, relative: bool) -> np.ndarray:
    """Step per coordinate of flat x: eps (scalar or per coordinate), times max(1, |x_i|) if relative."""
    eps = np.asarray(eps, dtype=np.float64)
    h = np.broadcast_to(eps.reshape(-1) if eps.ndim else eps, x.shape)
    return h * np.maximum(1.0, np.abs(x)) if relative else h


@functools.lru_cache(maxsize=256)
def _compiled(f: Callable, kind: str, num_args: int) -> Callable:
    """Jitted transforms of f(x, *args), cached per (f, kind) so repeated checks reuse them."""
    batch_axes = (0,) + (None,) * num_args
    if kind == "value_and_grad":
        return jax.jit(jax.value_and_grad(f))
    if kind == "values":
        return jax.jit(jax.vmap(f, in_axes=batch_axes))
    if kind == "jvps":
        def jvp_along(v, x, *args):
            return jax.jvp(lambda y: f(y, *args), (x,), (v,))[1]
        return jax.jit(jax.vmap(jvp_along, in_axes=(0,) + (None,) * (num_args + 1)))
    raise ValueError(f"unknown transform {kind!r}")


def compiled_value_and_grad(f: Callable, num_args: int = 0) -> Callable:
    """``jax.jit(jax.value_and_grad(f))`` for f(x, *args) with num_args extra arguments,
    shared with the checks below (one compilation per f, shapes and dtype)."""
    return _compiled(f, "value_and_grad", num_args)


def _evaluate_many(f: Callable, xs: np.ndarray, args: tuple, batched: bool) -> np.ndarray:
    """f(x, *args) at each row x of xs (k, ...) -> (k,) float64; one vmapped call when batched."""
    if batched:
        values = _compiled(f, "values", len(args))(jnp.asarray(xs), *args)
        return np.asarray(values, dtype=np.float64)
    return np.asarray([float(f(jnp.asarray(x), *args)) for x in xs])


def compare_gradients(autodiff, reference, atol: float = 1e-12) -> tuple[float, float]:
    """(component-wise, norm-wise) relative error of ``autodiff`` against ``reference``.

    component-wise: max_i |g_i - d_i| / max(||g||_inf, ||d||_inf, atol);
    norm-wise: ||g - d||_2 / max(||g||_2, ||d||_2, atol). inf if anything is non-finite.
    """
    g = np.asarray(autodiff, dtype=np.float64).reshape(-1)
    d = np.asarray(reference, dtype=np.float64).reshape(-1)
    if not (np.all(np.isfinite(g)) and np.all(np.isfinite(d))):
        return float("inf"), float("inf")
    diff = g - d
    inf_scale = max(np.max(np.abs(g), initial=0.0), np.max(np.abs(d), initial=0.0), atol)
    two_scale = max(np.linalg.norm(g), np.linalg.norm(d), atol)
    return float(np.max(np.abs(diff), initial=0.0) / inf_scale), float(np.linalg.norm(diff) / two_scale)


def _offsets_points(x: np.ndarray, offsets: np.ndarray, richardson: bool) -> np.ndarray:
    """Evaluation points x +- o (and x +- o / 2 with Richardson) for offsets o (k, *x.shape)."""
    blocks = [x + offsets, x - offsets]
    if richardson:
        blocks += [x + 0.5 * offsets, x - 0.5 * offsets]
    return np.concatenate(blocks)


def _central(f: Callable, x: np.ndarray, offsets: np.ndarray, steps: np.ndarray, args: tuple,
             batched: bool, richardson: bool) -> tuple[np.ndarray, np.ndarray]:
    """(derivatives (k,), spread (k,)) of f along offsets (k, *x.shape) of lengths steps (k,).

    D(h) = (f(x + o) - f(x - o)) / (2 h); with Richardson the estimate is (4 D(h/2) - D(h)) / 3
    and spread = |D(h) - D(h/2)|; without, spread is NaN (not measured).
    """
    k = offsets.shape[0]
    values = _evaluate_many(f, _offsets_points(x, offsets, richardson), args, batched)
    d_full = (values[:k] - values[k:2 * k]) / (2.0 * steps)
    if not richardson:
        return d_full, np.full(k, np.nan)
    d_half = (values[2 * k:3 * k] - values[3 * k:]) / steps
    return (4.0 * d_half - d_full) / 3.0, np.abs(d_full - d_half)


def _coordinate_differences(f, x, eps, args, relative, richardson, batched):
    h = _steps(x.reshape(-1), eps, relative)
    offsets = np.diag(h).reshape((x.size,) + x.shape)
    d, spread = _central(f, x, offsets, h, tuple(args), batched, richardson)
    return d.reshape(x.shape), spread.reshape(x.shape)


def finite_difference_gradient(f: Callable, x, eps=1e-6, *, args: tuple = (), relative: bool = True,
                               richardson: bool = False, batched: bool = True) -> np.ndarray:
    """Central-difference gradient of a scalar f(x, *args) at x (any shape), same shape as x.

    Coordinate i is stepped by h_i = eps_i * max(1, |x_i|) (relative=True) or eps_i, where
    eps is a scalar or an array of x's size (inputs of different scales need different
    steps); the estimate is (f(x + h_i e_i) - f(x - h_i e_i)) / (2 h_i), Richardson-
    extrapolated with the half step when ``richardson``. ``batched`` evaluates all points
    with one ``jax.vmap`` over x (f must be vmappable); otherwise one call each. ``args``
    are passed through unchanged (arrays in them are traced, not baked in).
    """
    x = np.asarray(x, dtype=np.float64)
    return _coordinate_differences(f, x, eps, args, relative, richardson, batched)[0]


def random_directions(seed: int | jax.Array, num_directions: int, shape) -> np.ndarray:
    """(num_directions, *shape) float64 directions of unit 2-norm (normalised Gaussians).

    seed: an int (NumPy generator) or a JAX PRNG key.
    """
    size = int(np.prod(shape))
    if isinstance(seed, (int, np.integer)):
        raw = np.random.default_rng(int(seed)).standard_normal((num_directions, size))
    else:
        raw = np.array(jax.random.normal(seed, (num_directions, size)), dtype=np.float64)
    raw /= np.linalg.norm(raw, axis=1, keepdims=True)
    return raw.reshape((num_directions,) + tuple(shape))


class DirectionalCheck(NamedTuple):
    """Directional derivatives along unit directions v_j, each (num_directions,).

    reverse: grad(f)(x) . v_j;  forward: jax.jvp of f along v_j;  finite_difference: central
    difference along v_j;  rel_error: the larger of the two modes' errors against it,
    divided by max(||g||_2, |d_v|, atol);  spread: |D(h) - D(h/2)| on the same scale (NaN
    without Richardson).
    """

    rel_error: np.ndarray
    reverse: np.ndarray
    forward: np.ndarray
    finite_difference: np.ndarray
    spread: np.ndarray


def directional_check(f: Callable, x, key: int | jax.Array = 0, num_directions: int = 8,
                      eps: float = 1e-6, *, args: tuple = (), atol: float = 1e-12,
                      richardson: bool = False, forward: bool = True, batched: bool = True,
                      details: bool = False):
    """Relative errors (num_directions,) of reverse- and forward-mode directional derivatives.

    Directions are random unit vectors from ``key`` (an int seed or a PRNG key;
    ``random_directions``). The error along v is max(|g.v - d_v|, |jvp_v - d_v|) /
    max(||g||_2, |d_v|, atol), d_v the central difference with step eps along v (Richardson-
    extrapolated if asked). ``forward=False`` skips forward mode (one compilation less;
    ``forward`` is then NaN). ``details=True`` returns a ``DirectionalCheck``.
    """
    args = tuple(args)
    x = np.asarray(x, dtype=np.float64)
    dirs = random_directions(key, num_directions, x.shape)
    xj = jnp.asarray(x)
    _, grad = _compiled(f, "value_and_grad", len(args))(xj, *args)
    grad = np.asarray(grad, dtype=np.float64)
    reverse = np.tensordot(dirs, grad, axes=grad.ndim)
    if forward:
        fwd = np.asarray(_compiled(f, "jvps", len(args))(jnp.asarray(dirs), xj, *args), dtype=np.float64)
    else:
        fwd = np.full(num_directions, np.nan)
    fd, spread = _central(f, x, eps * dirs, np.full(num_directions, float(eps)), args, batched, richardson)
    scale = np.maximum(np.maximum(np.linalg.norm(grad), np.abs(fd)), atol)
    err = np.abs(reverse - fd) / scale
    if forward:
        err = np.maximum(err, np.abs(fwd - fd) / scale)
    err = np.where(np.isfinite(err), err, np.inf)
    if details:
        return DirectionalCheck(rel_error=err, reverse=reverse, forward=fwd, finite_difference=fd,
                                spread=spread / scale)
    return err


class GradCheckResult(NamedTuple):
    """Outcome of ``check_gradient``.

    max_rel_error: max_i |g_i - d_i| / max(||g||_inf, ||d||_inf, atol);
    norm_rel_error: ||g - d||_2 / max(||g||_2, ||d||_2, atol);
    finite: value and autodiff gradient free of NaN/inf;
    value: f(x); autodiff: jax.grad(f)(x); finite_difference: central differences;
    eps: the step parameter (scalar or per coordinate);
    spread: per coordinate |D(h) - D(h/2)| (NaN without Richardson), same shape as x.
    """

    max_rel_error: float
    norm_rel_error: float
    finite: bool
    value: float
    autodiff: np.ndarray
    finite_difference: np.ndarray
    eps: float | np.ndarray
    spread: np.ndarray

    def ok(self, tol: float) -> bool:
        return bool(self.finite and self.max_rel_error <= tol)

    def relative_spread(self, atol: float = 1e-12) -> float:
        """max_i spread_i / max(||g||_inf, ||d||_inf, atol): the finite differences' own
        disagreement between steps h and h/2, on the scale of ``max_rel_error``."""
        scale = max(np.max(np.abs(self.autodiff), initial=0.0),
                    np.max(np.abs(self.finite_difference), initial=0.0), atol)
        return float(np.max(self.spread, initial=0.0) / scale)


def check_gradient(f: Callable, x, eps=1e-6, *, args: tuple = (), relative: bool = True,
                   richardson: bool = False, atol: float = 1e-12, batched: bool = True) -> GradCheckResult:
    """Compare ``jax.grad`` of scalar f(x, *args) at x with central differences (float64).

    Pass arrays that are not differentiated (scene, expert, solver) in ``args``: they are
    traced, so checks at many scenes reuse one compilation of f's transforms.
    """
    args = tuple(args)
    x = np.asarray(x, dtype=np.float64)
    value, grad = _compiled(f, "value_and_grad", len(args))(jnp.asarray(x), *args)
    value = float(value)
    grad = np.asarray(grad, dtype=np.float64)
    fd, spread = _coordinate_differences(f, x, eps, args, relative, richardson, batched)
    finite = bool(np.isfinite(value) and np.all(np.isfinite(grad)))
    max_rel, norm_rel = compare_gradients(grad, fd, atol)
    return GradCheckResult(max_rel_error=max_rel, norm_rel_error=norm_rel, finite=finite, value=value,
                           autodiff=grad, finite_difference=fd,
                           eps=float(eps) if np.ndim(eps) == 0 else np.asarray(eps, dtype=np.float64),
                           spread=spread)


# ------------------------------------------------------------------------------------------
# training losses through QP + unrolled projection: the functions diffproj.learn.losses
# defines and diffproj train vmaps (reconstruction_loss, residual_sum_loss, mlp_loss, ...)


def project_behaviour(p, lam0, scene: Scene, solver: ProjectionSolver, iterations: int | None = None):
    """``learn.losses.project_behaviour`` without the clipping of p: the raw map
    p -> QP -> projection, for properties that must hold for any input."""
    return losses.project_behaviour(p, lam0, scene, solver, iterations, clip=False)


# ------------------------------------------------------------------------------------------
# smoothness diagnostics


def _path(solver: ProjectionSolver, xi_star, scene: Scene, lam0):
    """(xi (N + 1, 2n), lam (N + 1, 2n)): start, then N single-iteration runs chained.

    The solver's full state is carried: its ``state`` (duals, iteration count and penalty
    ramp) when it has one (then lam0 only seeds the first run), else the multipliers ``lam``.
    """
    ramp = solver.config.admm.iterations
    first = solver.run(xi_star, scene, iterations=1, state=solver.init(xi_star, scene, lam0=lam0, ramp=ramp))
    exact = getattr(first, "state", None)

    def body(carry, _):
        xi, lam, st = carry
        if exact is None:
            state = solver.run(xi_star, scene, lam0=lam, xi0=xi, iterations=1)
        else:  # the full solver state (duals, iteration count, penalty ramp)
            state = solver.run(xi_star, scene, iterations=1, state=st)
        return (state.xi, state.lam, getattr(state, "state", None)), (state.xi, state.lam)

    carry = (first.xi, first.lam, exact)
    _, (xis, lams) = jax.lax.scan(body, carry, None, length=max(solver.config.admm.iterations - 1, 0))
    xis = jnp.concatenate([xi_star[None], first.xi[None], xis])[: solver.config.admm.iterations + 1]
    lams = jnp.concatenate([lam0[None], first.lam[None], lams])[: solver.config.admm.iterations + 1]
    return xis, lams


_batched_path = jax.jit(jax.vmap(_path, in_axes=(None, 0, None, 0)))


def iterates(xi_star, scene: Scene, solver: ProjectionSolver, lam0=None) -> tuple[np.ndarray, np.ndarray]:
    """All iterates of runs: (xi (..., N + 1, 2n), lam (..., N + 1, 2n)); index 0 is (xi*, lam0).

    xi_star: (2n,) or (B, 2n); lam0: None (zeros), (2n,) or (B, 2n). Chains N =
    solver.config.admm.iterations calls of ``solver.run(xi*, scene, lam0=lam_k, xi0=xi_k,
    iterations=1)``, i.e. the same update as the unrolled scan.
    """
    xi_star = jnp.asarray(xi_star)
    single = xi_star.ndim == 1
    xs = jnp.atleast_2d(xi_star)
    lam = jnp.zeros_like(xs) if lam0 is None else jnp.broadcast_to(jnp.asarray(lam0, xs.dtype), xs.shape)
    xis, lams = _batched_path(solver, xs, scene, lam)
    xis, lams = np.asarray(xis), np.asarray(lams)
    return (xis[0], lams[0]) if single else (xis, lams)


class _Samples(NamedTuple):
    x: np.ndarray
    y: np.ndarray
    xd: np.ndarray
    yd: np.ndarray
    xdd: np.ndarray
    ydd: np.ndarray
    obs_x: np.ndarray  # (K active, num)
    obs_y: np.ndarray


def _samples(xi, scene: Scene, solver: ProjectionSolver) -> _Samples:
    basis = make_basis(solver.basis_config)
    xi = np.asarray(xi, dtype=np.float64)
    obs = np.asarray(scene.obstacles, dtype=np.float64)[np.asarray(scene.mask) > 0]
    return _Samples(*evaluate_axes(xi, basis.W), *evaluate_axes(xi, basis.Wd), *evaluate_axes(xi, basis.Wdd),
                    *predict_obstacles(obs, basis.t))


def kink_margin(xi, scene: Scene, solver: ProjectionSolver) -> dict[str, float]:
    """Distance of coefficients xi (..., 2n) from the non-smooth points of the projection step.

    Per constraint type, the smallest over samples (and leading dims) of
    obstacle: |r - 1| with r the normalised ellipse radius (active obstacles only);
    velocity: |speed - v_max| (and |speed - v_min| when v_min > 0); acceleration:
    |accel - a_max|; lane: |y - lower|, |y - upper|. Units: - , m/s, m/s^2, m.
    These are kinks of the step when it projects F xi itself; a solver that projects
    shifted points (ADMM: F xi + u) has its kinks elsewhere, so this is only a diagnostic.
    """
    cfg = solver.config
    s = _samples(xi, scene, solver)
    out = {}
    if s.obs_x.shape[0]:
        r = np.hypot((s.x[..., None, :] - s.obs_x) / cfg.problem.ellipse_a, (s.y[..., None, :] - s.obs_y) / cfg.problem.ellipse_b)
        out["obstacle"] = float(np.min(np.abs(r - 1.0)))
    else:
        out["obstacle"] = float("inf")
    speed = np.hypot(s.xd, s.yd)
    vel = np.abs(speed - cfg.problem.v_max)
    if cfg.problem.v_min > 0:
        vel = np.minimum(vel, np.abs(speed - cfg.problem.v_min))
    out["velocity"] = float(np.min(vel))
    out["acceleration"] = float(np.min(np.abs(np.hypot(s.xdd, s.ydd) - cfg.problem.a_max)))
    lower, upper = np.asarray(scene.lanes, dtype=np.float64)
    out["lane"] = float(min(np.min(np.abs(s.y - lower)), np.min(np.abs(s.y - upper))))
    return out
