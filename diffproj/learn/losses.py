"""The training losses: per sample, through the clipped behavioural QP and the unrolled
projection. ``learn.train`` vmaps them over a batch; ``verify.gradcheck`` checks the
gradients of these same functions against finite differences.

Notation: p (2m,) = [v_1..v_m (m/s), y_1..y_m (m)] behavioural inputs, lam0 (2n,) the
projection's initial coefficient-space multipliers, K the unrolled iterations, xi_k the
k-th iterate (xi_0 = xi*, the QP output), c_res(xi) the residual ``Residuals.total``.

CVAE (supervised), z = mean + std eps from the encoder:
    ||W xi_K - tau_e||^2 / (2 num) + beta KL(q || N(0, I)) + s residual_sum
MLP (self-supervised), ``objective="residual-sum"``: the meta-cost with its residual part
summed over the iterations,
    residual_sum + w_speed ||xd_K - v_des|| / sqrt(num) [+ w_lane edge_term(xi_K)]
``objective="meta-cost"`` (what ``diffproj train`` uses by default and the shipped MLP was
trained with): the paper's meta-cost of the last iterate, the selection's own
``selection.meta_cost`` with weight w (s/m) on the L2 speed deviation over the num samples,
    c_res(xi_K) + w ||xd_K - v_des||_2 [+ w_lane edge_term(xi_K)]
where the optional lane-keeping term edge_term (m^2) is the mean squared depth by which the
lateral positions of xi_K enter a band of width ``band`` inside either lane bound.

``gradient="implicit"`` (both losses): the data term (reconstruction, speed) is taken at
the polished fixed point instead of xi_K, and differentiated by the implicit function
theorem (``diffproj.implicit.project_implicit``), not through the iterations; the residual
sum stays unrolled over K iterations (a fixed point has no iterates to sum over).

``detached=D`` (both losses, unrolled only): D iterations first, their result's gradient stopped,
then the K unrolled ones continue the same run; every term is taken after D + K iterations and
its gradient is the truncated one of the last K (none reaches lam0).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..basis import evaluate_axes, make_basis
from ..behaviour import clip_behaviour
from ..implicit import project_implicit
from ..projection import ProjectionSolver, ProjectionState
from ..scene import Scene
from ..config import SelectionConfig
from ..selection import meta_cost, speed_deviation


def residual_sum(total) -> jax.Array:
    """Sum of c_res over the iterates the projection produced, k = 1..K, from the history
    ``total`` (..., K + 1); with K = 0 (no projection, the ablation), c_res of xi_0 = xi*.

    Entry 0 (the QP output) is left out when there are iterates: it depends on the network
    only through p, and the projection's job is to remove it, so the loss rewards the
    iterates, not the anchor. (Summing k = 0..K is as defensible; k >= 1 is what the shipped
    weights were trained with, so their training runs reproduce.)
    """
    total = jnp.asarray(total)
    return jnp.sum(total[..., 1:], axis=-1) if total.shape[-1] > 1 else total[..., 0]


def project_behaviour(p, lam0, scene: Scene, solver: ProjectionSolver, iterations: int | None = None, *,
                      clip: bool = True) -> ProjectionState:
    """Inputs p (2m,) clipped to their ranges (``behaviour.clip_behaviour``, as the learned
    planners clip them when driving; ``clip=False`` skips it), the QP xi*(p, ego), then
    ``iterations`` (default: the solver's) projection iterations from lam0 (2n,) or None.

    Works in p's dtype (the scene is cast to it). Returns the ``ProjectionState``.
    """
    xi_star, scene = behaviour_anchor(p, scene, solver, clip=clip)
    return solver.run(xi_star, scene, lam0=lam0, iterations=iterations)


def behaviour_anchor(p, scene: Scene, solver: ProjectionSolver, *, clip: bool = True):
    """(xi* (2n,), scene in p's dtype): the QP solution of the inputs p (2m,), clipped to
    their ranges unless ``clip=False``; the anchor every projection of p starts from."""
    p = jnp.asarray(p)
    scene = scene.astype(p.dtype)
    if clip:
        p = clip_behaviour(p, scene.lanes, solver.config.problem.v_max, solver.behaviour_config.num_segments)
    return solver.qp.solve(p, scene.ego), scene


GRADIENTS = ("unrolled", "implicit")


def implicit_fixed_point(p, scene: Scene, solver: ProjectionSolver, iterations: int | None = None, *,
                         clip: bool = True) -> jax.Array:
    """The polished projection xi (2n,) of the clipped inputs p (2m,) after ``iterations``
    (default: the solver's) ADMM iterations; reverse mode by implicit differentiation."""
    xi_star, scene = behaviour_anchor(p, scene, solver, clip=clip)
    return project_implicit(solver, xi_star, scene, iterations)


def _projections(p, lam0, scene: Scene, solver: ProjectionSolver, iterations: int | None, gradient: str,
                 detached: int = 0):
    """(the unrolled ProjectionState, the point the data term is taken at): its xi_K, or
    with ``gradient="implicit"`` the polished fixed point; the QP is solved once.

    ``detached`` > 0: that many iterations run first with their result's gradient stopped,
    then the ``iterations`` differentiated ones continue them (one penalty ramp over both):
    the loss sees the iterate after detached + iterations, and its gradient reaches p only
    through the anchor xi*(p) of the last ``iterations`` (truncated backpropagation; lam0
    then gets none). The history holds the differentiated iterations only."""
    if gradient not in GRADIENTS:
        raise ValueError(f"gradient must be one of {GRADIENTS}, got {gradient!r}")
    xi_star, scene = behaviour_anchor(p, scene, solver)
    if detached > 0:
        if gradient != "unrolled":
            raise ValueError("detached iterations need gradient='unrolled'")
        k = solver.config.admm.iterations if iterations is None else int(iterations)
        first = solver.run(xi_star, scene, lam0=lam0, iterations=int(detached), ramp=int(detached) + k)
        state = solver.run(xi_star, scene, state=jax.lax.stop_gradient(first.state), iterations=k)
    else:
        state = solver.run(xi_star, scene, lam0=lam0, iterations=iterations)
    return state, state.xi if gradient == "unrolled" else project_implicit(solver, xi_star, scene)


def trajectory_positions(xi, solver: ProjectionSolver) -> jax.Array:
    """Sampled positions (2 num,) = [W c_x, W c_y] (m) of coefficients xi (2n,)."""
    xi = jnp.asarray(xi)
    return jnp.concatenate(evaluate_axes(xi, jnp.asarray(make_basis(solver.basis_config).W, xi.dtype)))


def reconstruction_error(xi, expert_xy, solver: ProjectionSolver) -> jax.Array:
    """Mean squared error (m^2) of the positions of xi (2n,) against an expert trajectory
    expert_xy (2 num,): num x positions, then num y positions."""
    traj = trajectory_positions(xi, solver)
    return jnp.mean((traj - jnp.asarray(expert_xy, traj.dtype)) ** 2)


def speed_term(xi, v_des, solver: ProjectionSolver) -> jax.Array:
    """||xd - v_des||_2 / sqrt(num) (m/s): the meta-cost's speed part, RMS over the samples."""
    num = solver.basis_config.num_samples
    return speed_deviation(xi, v_des, solver.basis_config) / jnp.sqrt(jnp.asarray(num, jnp.asarray(xi).dtype))


def edge_term(xi, lanes, solver: ProjectionSolver, band: float) -> jax.Array:
    """Mean over the samples of relu(y - (upper - band))^2 + relu((lower + band) - y)^2 (m^2):
    how far the lateral positions y of xi (2n,) reach into the ``band`` (m) inside the lane
    bounds lanes = (lower, upper) (m, ego-relative). Zero for a trajectory that keeps
    ``band`` away from both road edges."""
    num = solver.basis_config.num_samples
    y = trajectory_positions(xi, solver)[num:]
    lanes = jnp.asarray(lanes, y.dtype)
    return jnp.mean(jax.nn.relu(y - (lanes[1] - band)) ** 2 + jax.nn.relu((lanes[0] + band) - y) ** 2)


def kl_divergence(mean, std) -> jax.Array:
    """KL(N(mean, diag std^2) || N(0, I)) of an encoder output (latent,), in nats."""
    return 0.5 * jnp.sum(mean**2 + std**2 - 1.0 - 2.0 * jnp.log(std), axis=-1)


def reconstruction_loss(p, lam0, scene: Scene, expert_xy, solver: ProjectionSolver,
                        iterations: int | None = None) -> jax.Array:
    """The CVAE's data term: ``reconstruction_error`` of the projected xi_K (m^2)."""
    state = project_behaviour(p, lam0, scene, solver, iterations)
    return reconstruction_error(state.xi, expert_xy, solver)


def residual_sum_loss(p, lam0, scene: Scene, solver: ProjectionSolver, iterations: int | None = None) -> jax.Array:
    """``residual_sum`` of the projection of p from lam0 (both training losses' residual part)."""
    return residual_sum(project_behaviour(p, lam0, scene, solver, iterations).history.total)


def cvae_loss(mean, std, p, lam0, scene: Scene, expert_xy, solver: ProjectionSolver, *, beta,
              residual_weight: float, iterations: int | None = None,
              gradient: str = "unrolled", detached: int = 0) -> tuple[jax.Array, dict]:
    """(loss, parts) of one sample: reconstruction + beta KL + residual_weight residual_sum.

    mean, std (latent,): the encoder's q(z | obs, expert); p, lam0: decoded from z.
    """
    state, point = _projections(p, lam0, scene, solver, iterations, gradient, detached)
    recon = reconstruction_error(point, expert_xy, solver)
    kl = kl_divergence(mean, std)
    res = residual_sum(state.history.total)
    return recon + beta * kl + residual_weight * res, {"reconstruction": recon, "kl": kl, "residual_sum": res}


MLP_OBJECTIVES = ("residual-sum", "meta-cost")


def mlp_loss(p, lam0, scene: Scene, solver: ProjectionSolver, *, speed_weight: float,
             iterations: int | None = None, gradient: str = "unrolled", lane_weight: float = 0.0,
             lane_band: float = 1.0, objective: str = "residual-sum",
             meta_weight: float = 0.01, detached: int = 0) -> tuple[jax.Array, dict]:
    """(loss, parts) of one sample. ``residual-sum``: residual_sum + speed_weight speed_term
    (of xi_K). ``meta-cost``: c_res(xi_K) + meta_weight ||xd_K - v_des||_2 (``meta_cost``).
    Either plus lane_weight edge_term (of xi_K, band lane_band m) when lane_weight > 0.
    ``detached``: iterations before the K differentiated ones (``_projections``)."""
    if objective not in MLP_OBJECTIVES:
        raise ValueError(f"objective must be one of {MLP_OBJECTIVES}, got {objective!r}")
    state, point = _projections(p, lam0, scene, solver, iterations, gradient, detached)
    if objective == "meta-cost":
        res = state.history.total[-1]
        loss = meta_cost(point, res, scene.v_des, SelectionConfig(speed_weight=meta_weight), solver.basis_config)
        parts = {"residual": res, "speed_deviation_l2": speed_deviation(point, scene.v_des, solver.basis_config)}
    else:
        res = residual_sum(state.history.total)
        speed = speed_term(point, scene.v_des, solver)
        loss, parts = res + speed_weight * speed, {"residual_sum": res, "speed_deviation": speed}
    if lane_weight > 0:
        edge = edge_term(point, scene.lanes, solver, lane_band)
        loss, parts = loss + lane_weight * edge, parts | {"edge": edge}
    return loss, parts
