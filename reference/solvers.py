"""Projection solvers that ``python -m reference.compare --solver NAME|module:function`` can verify.

Protocol (docs/solver-plugins.md): a solver is a callable

    fn(xi_star, scene, iterations, config) -> (xi, residual)

    xi_star:    np.ndarray (B, 22), the behavioural QP outputs (projection anchors), in the
                run's dtype (``--dtype``; float64 by default)
    scene:      diffproj.scene.Scene (NumPy float64 arrays; obstacles padded to
                config.problem.max_obstacles slots, mask marks the real ones)
    iterations: int >= 1 (``--iterations``); a solver may interpret it as a budget
    config:     diffproj.config.ProjectionConfig (ellipse, bounds, penalties)
    returns     xi (B, 22) the projected coefficients and residual (B,) the constraint
                residual c_res of that xi (``residual_of`` computes the project's c_res
                for any xi, so a plug-in need not implement it)

It must not modify its inputs and must return finite arrays (non-finite values count as
not converged). Register a new built-in with one line in ``SOLVERS``.
"""

from __future__ import annotations

import functools
import importlib
from typing import Callable

import numpy as np

Solver = Callable[..., tuple[np.ndarray, np.ndarray]]


class SolverSpecError(ValueError):
    """--solver names nothing usable (unknown name, module or attribute)."""


class PluginError(Exception):
    """A solver plug-in that raised or called ``sys.exit``: a bug in the plug-in (exit 3)."""


@functools.lru_cache(maxsize=16)
def _residual_fn(config, dtype_name: str):
    import jax

    from diffproj.projection import ProjectionSolver

    solver = ProjectionSolver(config)
    return jax.jit(jax.vmap(lambda xi, scene: solver.residuals(xi, scene).total, in_axes=(0, None)))


def residual_of(xi, scene, config) -> np.ndarray:
    """c_res (B,) of coefficients xi (B, 22) in ``scene``: the project's residual (sum of
    the obstacle, velocity, acceleration and lane violation norms), in xi's dtype."""
    import jax.numpy as jnp

    xi = jnp.asarray(xi)
    fn = _residual_fn(config, xi.dtype.name)
    return np.asarray(fn(xi, scene.astype(xi.dtype)))


@functools.lru_cache(maxsize=16)
def _diffproj_fn(config, iterations: int):
    import jax

    from diffproj.projection import ProjectionSolver, project_batch

    solver = ProjectionSolver(config)

    def run(xi_star, scene):
        state = project_batch(solver, xi_star, scene, iterations=iterations)
        return state.xi, state.history.total[:, -1]

    return jax.jit(run)


def diffproj_solver(xi_star, scene, iterations, config):
    """This project's batched projection (``project_batch``), in xi_star's dtype."""
    import jax.numpy as jnp

    xi_star = jnp.asarray(xi_star)
    xi, res = _diffproj_fn(config, int(iterations))(xi_star, scene.astype(xi_star.dtype))
    return np.asarray(xi), np.asarray(res)


@functools.lru_cache(maxsize=16)
def _diffproj_solve_fn(config, iterations: int):
    import jax

    from diffproj.projection import ProjectionSolver

    solver = ProjectionSolver(config.replace(admm=config.admm.replace(iterations=iterations)))

    def solve(xi_star, scene):
        out = jax.vmap(lambda x: solver.solve(x, scene, max_iterations=iterations))(xi_star)
        return out.xi, out.residual.total, out.iterations

    return jax.jit(solve)


def diffproj_solve_solver(xi_star, scene, iterations, config):
    """This project's tolerance mode (``ProjectionSolver.solve``): the penalty ramp spans
    ``iterations``, which is also the cap; each sample stops once converged. The iterations
    used are kept in ``diffproj_solve_solver.last_iterations`` (B,)."""
    import jax.numpy as jnp

    xi_star = jnp.asarray(xi_star)
    xi, res, its = _diffproj_solve_fn(config, int(iterations))(xi_star, scene.astype(xi_star.dtype))
    diffproj_solve_solver.last_iterations = np.asarray(its)
    return np.asarray(xi), np.asarray(res)


@functools.lru_cache(maxsize=16)
def _diffproj_polish_fn(config, iterations: int):
    import jax

    from diffproj.projection import ProjectionSolver
    from diffproj.projection.polish import run_polished

    solver = ProjectionSolver(config)

    def run(xi_star, scene):
        out, _ = jax.vmap(lambda x: run_polished(solver, x, scene, iterations=iterations))(xi_star)
        return out.xi, out.residual.total

    return jax.jit(run)


def diffproj_polish_local_solver(xi_star, scene, iterations, config):
    """The batched projection (``iterations`` fixed ADMM iterations, as ``diffproj``) followed
    by ``diffproj.projection.polish.polish`` (``run_polished``): sequential convex steps with exact
    interior-point QPs from the ADMM iterates at ``POLISH_STARTS`` of the run, each ending at a
    KKT point near its start; the best is kept. Each sample on its own."""
    import jax.numpy as jnp

    xi_star = jnp.asarray(xi_star)
    xi, res = _diffproj_polish_fn(config, int(iterations))(xi_star, scene.astype(xi_star.dtype))
    return np.asarray(xi), np.asarray(res)


def diffproj_polish_solver(xi_star, scene, iterations, config):
    """``diffproj.multistart.polish_batch``: ``diffproj-polish-local`` for every sample, then
    each sample polished again from its siblings' answers and from a small plan grid (braking,
    slowing, keeping speed; in lane and towards each lane centre), the best answer kept. The
    default of ``reference.compare``."""
    import jax.numpy as jnp

    from diffproj.multistart import polish_batch

    xi_star = jnp.asarray(xi_star)
    out = polish_batch(_solver(config), xi_star, scene, iterations=int(iterations))
    return np.asarray(out.xi), np.asarray(out.residual.total)


# its stages compile once per batch shape and road (cached), and a call costs tens of seconds:
# compare times its first call of each shape with the compilation in it rather than call it twice
diffproj_polish_solver.warm_up = False


@functools.lru_cache(maxsize=16)
def _solver(config):
    from diffproj.projection import ProjectionSolver

    return ProjectionSolver(config)


def paper_solver(xi_star, scene, iterations, config):
    """The paper's fixed-point iteration (reference/paper.py), NumPy float64."""
    from .paper import paper_projection

    xi = paper_projection(np.asarray(xi_star, np.float64), scene, iterations, config)
    return xi, residual_of(xi, scene, config)


#: name -> solver; adding a built-in plug-in is one line here
SOLVERS: dict[str, Solver] = {
    "diffproj-polish": diffproj_polish_solver,
    "diffproj-polish-local": diffproj_polish_local_solver,
    "diffproj": diffproj_solver,
    "diffproj-solve": diffproj_solve_solver,
    "paper": paper_solver,
}


def resolve_solver(spec: str) -> tuple[str, Solver]:
    """(label, callable) for a registered NAME or an importable ``module:function``."""
    if spec in SOLVERS:
        return spec, SOLVERS[spec]
    if ":" not in spec:
        raise SolverSpecError(f"--solver {spec!r}: not a built-in ({', '.join(SOLVERS)}) "
                              "and not of the form module:function")
    module_name, _, attr = spec.partition(":")
    if not module_name or not attr or not all(part.isidentifier() for part in module_name.split(".")) \
            or not attr.isidentifier():
        raise SolverSpecError(f"--solver {spec!r}: expected module:function, both Python names "
                              "(e.g. mypackage.solvers:my_solver)")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise SolverSpecError(f"--solver {spec!r}: cannot import module {module_name!r} ({exc})") from None
    except SystemExit as exc:
        raise PluginError(f"solver plug-in module {module_name!r} called sys.exit({exc.code!r}) while being "
                          "imported: a bug in the plug-in") from None
    fn = getattr(module, attr, None)
    if not callable(fn):
        raise SolverSpecError(f"--solver {spec!r}: module {module_name!r} has no callable {attr!r}")
    return spec, fn
