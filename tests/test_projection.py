import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffproj.config import ProjectionConfig
from diffproj.constraints import acceleration_residual, obstacle_residual, velocity_residual
from diffproj.projection import ProjectionSolver, project_batch
from diffproj.qp import BehaviouralQP
from diffproj.scene import make_scene
from diffproj.tolerances import tolerances_for

# Behaviours in `easy_scene` whose QP output collides or leaves bounds and which the
# projection repairs: overtake on the left while speeding up, and go faster than the car
# ahead. Measured (float64): c_res 3.77 -> 0 by iteration 50 for the first; 1.92 -> 0 by
# iteration 100 for the second. With fixed penalties the iteration is not monotone, and
# some inputs (driving through the car ahead) stall at a non-zero residual: see docs/.
CONVERGING = np.array([[12.0, 14.0, 16.0, 16.0, 0.0, 2.0, 4.0, 4.0],
                       [14.0, 14.0, 14.0, 14.0, 0.0, 4.0, 4.0, 4.0]])
ITERATIONS_TO_CONVERGE = 100


def _project(scene, p, iterations, dtype=None, **cfg):
    p = jnp.asarray(p) if dtype is None else jnp.asarray(p, dtype)
    solver = ProjectionSolver(ProjectionConfig().updated(iterations=iterations, **cfg))
    xs = BehaviouralQP().solve(p, jnp.asarray(scene.ego, p.dtype))
    return xs, jax.jit(lambda x: project_batch(solver, x, scene))(xs)


def test_atan2_form_equals_trig_free_form(rng):
    """The closed form of reference-facts (atan2, then d) equals the algebraic residual."""
    a, b = 6.0, 3.2
    wc = rng.normal(scale=8.0, size=500)
    ws = rng.normal(scale=4.0, size=500)
    alpha = np.arctan2(a * ws, b * wc)
    d = np.maximum(1.0, (a * wc * np.cos(alpha) + b * ws * np.sin(alpha))
                   / (a**2 * np.cos(alpha) ** 2 + b**2 * np.sin(alpha) ** 2))
    ref_x = wc - a * d * np.cos(alpha)
    ref_y = ws - b * d * np.sin(alpha)
    with jax.enable_x64(True):
        rx, ry = obstacle_residual(jnp.asarray(wc), jnp.asarray(ws), 0.0, 0.0, a, b)
    np.testing.assert_allclose(rx, ref_x, atol=1e-10)
    np.testing.assert_allclose(ry, ref_y, atol=1e-10)
    # velocity and acceleration: angle form d = clip(|v|), e = d (cos, sin)
    vx, vy = rng.normal(scale=20, size=(2, 200))
    av = np.arctan2(vy, vx)
    dv = np.clip(vx * np.cos(av) + vy * np.sin(av), 0.5, 30.0)
    with jax.enable_x64(True):
        rvx, rvy = velocity_residual(jnp.asarray(vx), jnp.asarray(vy), 0.5, 30.0)
        rax, ray = acceleration_residual(jnp.asarray(vx), jnp.asarray(vy), 8.0)
    np.testing.assert_allclose(rvx, vx - dv * np.cos(av), atol=1e-10)
    np.testing.assert_allclose(rvy, vy - dv * np.sin(av), atol=1e-10)
    da = np.clip(np.hypot(vx, vy), 0.0, 8.0)
    np.testing.assert_allclose(rax, vx - da * np.cos(av), atol=1e-10)
    np.testing.assert_allclose(ray, vy - da * np.sin(av), atol=1e-10)


def test_residual_zero_outside_and_positive_inside():
    rx, ry = obstacle_residual(jnp.array([10.0, 1.0, 0.0]), jnp.array([0.0, 0.5, 0.0]), 0.0, 0.0, 6.0, 3.2)
    assert float(rx[0]) == 0.0 and float(ry[0]) == 0.0
    assert float(jnp.hypot(rx[1], ry[1])) > 0
    # exactly on the centre: pushed along +x by the semi-axis, not a NaN
    assert float(rx[2]) == pytest.approx(-6.0) and float(ry[2]) == 0.0


def test_converges_on_feasible_scene(x64, easy_scene):
    _, st = _project(easy_scene, CONVERGING, ITERATIONS_TO_CONVERGE)
    total = np.asarray(st.history.total)
    assert total.shape == (2, ITERATIONS_TO_CONVERGE + 1)
    assert np.all(total[:, 0] > 0.1)  # the QP output really violates something
    assert np.all(total[:, -1] <= tolerances_for("float64").projection_residual)
    # the fields agree with the total and with an independent evaluation
    res = ProjectionSolver().residuals(st.xi[1], easy_scene)
    assert float(res.total) == pytest.approx(float(total[1, -1]), abs=1e-12)


def test_residual_falls_over_the_batch(x64, easy_scene, rng):
    from .conftest import random_behaviours

    p = random_behaviours(rng, 64, lanes=(-3, 7))
    _, st = _project(easy_scene, p, 100)
    total = np.asarray(st.history.total)
    assert np.median(total[:, -1]) < 0.2 * np.median(total[:, 0])
    assert np.all(np.isfinite(total))


def test_obstacle_free_scene_converges(x64, free_scene, rng):
    from .conftest import random_behaviours

    p = random_behaviours(rng, 32, lanes=(-6, 6), speeds=(5, 28))
    # Measured on these 32 inputs (float64): max c_res 0.12 at 100 iterations, 7.8e-3 at 300,
    # 6.2e-3 at 1000; fixed-penalty iterations oscillate, so individual samples can
    # re-violate a bound late (lane residual 0.068 at iteration 600 for one of them).
    _, st = _project(free_scene, p, 1000)
    final = np.asarray(st.history.total)[:, -1]
    assert np.median(final) <= 1e-3
    assert np.percentile(final, 90) <= 1e-2
    assert np.all(np.asarray(st.history.obstacle) == 0.0)


def test_float32_agrees_with_float64(easy_scene):
    iters = 100
    _, st32 = _project(easy_scene, CONVERGING, iters, jnp.float32)
    assert st32.xi.dtype == jnp.float32
    with jax.enable_x64(True):
        _, st64 = _project(easy_scene, CONVERGING, iters, jnp.float64)
        assert st64.xi.dtype == jnp.float64
        xi64 = np.asarray(st64.xi)
    rel = np.max(np.abs(np.asarray(st32.xi, np.float64) - xi64)) / max(1.0, np.max(np.abs(xi64)))
    assert rel <= tolerances_for("float32").projection_dtype_agreement, rel


def test_masked_slots_change_nothing(x64, easy_scene):
    """A scene with empty slots equals the same scene with fewer slots."""
    small = make_scene(lanes=(-3.0, 7.0), ego=(10.0, 0.0, 0.0, 0.0),
                       obstacles=[(25.0, 0.0, 8.0, 0.0), (-20.0, 4.0, 11.0, 0.0)], max_obstacles=2)
    p = jnp.asarray(CONVERGING)
    xs = BehaviouralQP().solve(p, jnp.asarray(easy_scene.ego))
    a = project_batch(ProjectionSolver(ProjectionConfig().updated(iterations=40)), xs, easy_scene)
    b = project_batch(ProjectionSolver(ProjectionConfig().updated(iterations=40, max_obstacles=2)), xs, small)
    np.testing.assert_allclose(a.xi, b.xi, rtol=1e-10, atol=1e-9)
    # garbage in masked slots is ignored
    dirty = easy_scene._replace(obstacles=easy_scene.obstacles + (1 - easy_scene.mask)[:, None] * 3.0)
    c = project_batch(ProjectionSolver(ProjectionConfig().updated(iterations=40)), xs, dirty)
    np.testing.assert_allclose(a.xi, c.xi, rtol=1e-12, atol=1e-12)


def test_zero_obstacles_is_valid(free_scene):
    _, st = _project(free_scene, CONVERGING, 10, jnp.float32)
    assert np.all(np.isfinite(np.asarray(st.xi)))


def test_warm_start_continues_the_run(x64, easy_scene):
    """SolverState is the whole state: N + M iterations == N, then M continued from it."""
    xs, full = _project(easy_scene, CONVERGING, 30)
    solver = ProjectionSolver(ProjectionConfig().updated(iterations=30))
    init = jax.vmap(lambda x: solver.init(x, easy_scene))(xs)
    first = jax.vmap(lambda x, st: solver.run(x, easy_scene, iterations=20, state=st))(xs, init)
    second = jax.vmap(lambda x, st: solver.run(x, easy_scene, iterations=10, state=st))(xs, first.state)
    assert np.all(np.asarray(second.state.iteration) == 30)
    # step() is one iteration of the same map
    one = jax.vmap(lambda x, st: solver.step(x, easy_scene, st))(xs, first.state)
    ten = jax.vmap(lambda x, st: solver.run(x, easy_scene, iterations=1, state=st))(xs, first.state)
    np.testing.assert_allclose(one.xi, ten.xi, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(second.xi, full.xi, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(second.history.total[:, -1], full.history.total[:, -1], atol=1e-9)


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_history_entries_are_the_violation_of_each_iterate(dtype, dense_scene, rng):
    """History entry k is the violation of iterate k (iterate k from a run of k iterations on
    the same ramp, judged by ``residuals``). The loop sums the obstacle term over the slots
    first, ``residuals`` in one reduction: they differ by the rounding of a sum of K x N = 1000
    non-negative squares, at most (K N - 1) eps of it, with eps the dtype's machine epsilon."""
    from .conftest import random_behaviours

    x64 = dtype == "float64"
    with jax.enable_x64(x64):
        scene = dense_scene.astype(jnp.float64 if x64 else jnp.float32)
        p = jnp.asarray(random_behaviours(rng, 8, lanes=(-7, 7)), scene.ego.dtype)
        xs = BehaviouralQP().solve(p, scene.ego)
        solver = ProjectionSolver(ProjectionConfig().updated(iterations=12))
        full = jax.vmap(lambda x: solver.run(x, scene))(xs)
        init = jax.vmap(lambda x: solver.init(x, scene))(xs)
        terms = solver.config.problem.max_obstacles * solver.basis_config.num_samples
        rtol = (terms - 1) * float(jnp.finfo(scene.ego.dtype).eps)
        for k in (1, 5, 11):
            part = jax.vmap(lambda x, st: solver.run(x, scene, iterations=k, state=st))(xs, init)
            judged = jax.vmap(lambda x: solver.residuals(x, scene))(part.xi)
            assert np.any(np.asarray(judged.obstacle) > 1e-2)  # some iterates are inside a car
            np.testing.assert_allclose(np.asarray(full.history.obstacle[:, k]), np.asarray(judged.obstacle),
                                       rtol=rtol, atol=0)
            np.testing.assert_allclose(np.asarray(full.history.total[:, k]), np.asarray(judged.total), rtol=rtol,
                                       atol=0)


def test_warm_starts_are_keywords_and_a_state_excludes_the_others(easy_scene):
    """Warm starts go by keyword; a state holds its own iterate and duals, so passing lam0,
    xi0 or dual0 with it is refused instead of silently ignored."""
    solver = ProjectionSolver(ProjectionConfig().updated(iterations=2))
    xs = BehaviouralQP().solve(jnp.asarray(CONVERGING), jnp.asarray(easy_scene.ego, jnp.float32))
    state = solver.init(xs[0], easy_scene)
    with pytest.raises(TypeError):
        solver.run(xs[0], easy_scene, xs[0])
    with pytest.raises(TypeError):
        project_batch(solver, xs, easy_scene, xs)
    for name in ("lam0", "xi0", "dual0"):
        given = state.dual if name == "dual0" else state.xi
        with pytest.raises(ValueError, match=name):
            solver.run(xs[0], easy_scene, state=state, **{name: given})
        batched = jax.tree_util.tree_map(lambda a: jnp.stack([a, a]), (state, given))
        with pytest.raises(ValueError, match=name):
            project_batch(solver, xs, easy_scene, state=batched[0], **{name: batched[1]})


def test_multiplier_warm_start_is_an_exact_lift(x64, easy_scene, rng):
    """lam0 (coefficient space) is lifted to duals y with -F^T y = lam0."""
    solver = ProjectionSolver(ProjectionConfig().updated(iterations=0))
    xs = BehaviouralQP().solve(jnp.asarray(CONVERGING[0]), jnp.asarray(easy_scene.ego))
    lam0 = jnp.asarray(rng.normal(size=22))
    st = solver.run(xs, easy_scene, lam0=lam0)
    np.testing.assert_allclose(st.lam, lam0, rtol=1e-8, atol=1e-8)
    # and a warm start from a converged run's lam reaches a low residual faster than cold
    ref = solver.run(xs, easy_scene, iterations=200)
    cold = solver.run(xs, easy_scene, iterations=10)
    warm = solver.run(xs, easy_scene, lam0=ref.lam, xi0=ref.xi, iterations=10)
    assert float(warm.history.total[-1]) < float(cold.history.total[-1])


def test_equalities_hold_after_projection(x64, dense_scene, rng):
    from diffproj.basis import make_basis

    from .conftest import random_behaviours

    basis = make_basis()
    p = random_behaviours(rng, 16, lanes=(-7, 7))
    _, st = _project(dense_scene, p, 50)
    xi = np.asarray(st.xi)
    np.testing.assert_allclose(xi[:, :11] @ basis.W[0], 0.0, atol=1e-8)
    np.testing.assert_allclose(xi[:, :11] @ basis.Wd[0], 10.0, atol=1e-8)
    np.testing.assert_allclose(xi[:, 11:] @ basis.Wd[-1], 0.0, atol=1e-8)


def test_chunked_batch_equals_unchunked(x64, dense_scene, rng):
    from .conftest import random_behaviours

    p = random_behaviours(rng, 10, lanes=(-7, 7))
    xs = BehaviouralQP().solve(jnp.asarray(p), jnp.asarray(dense_scene.ego))
    whole = project_batch(ProjectionSolver(ProjectionConfig().updated(iterations=15)), xs, dense_scene)
    parts = project_batch(ProjectionSolver(ProjectionConfig().updated(iterations=15, chunk_size=4)), xs, dense_scene)
    np.testing.assert_allclose(parts.xi, whole.xi, rtol=1e-12, atol=1e-10)
    np.testing.assert_allclose(parts.history.total, whole.history.total, rtol=1e-10, atol=1e-10)


def test_planner_mode_without_history_gives_the_same_answer(dense_scene, rng):
    """history=False keeps only the final violation; the iterate, duals and final residual
    are those of the full-history run (float32, jit and vmap as the planners use it)."""
    from .conftest import random_behaviours

    p = random_behaviours(rng, 8, lanes=(-7, 7)).astype(np.float32)
    xs = BehaviouralQP().solve(jnp.asarray(p), jnp.asarray(dense_scene.ego, jnp.float32))
    run = jax.jit(lambda x, solver: project_batch(solver, x, dense_scene), static_argnums=1)
    full = run(xs, ProjectionSolver(ProjectionConfig().updated(iterations=20)))
    lean = run(xs, ProjectionSolver(ProjectionConfig().updated(iterations=20, history=False)))
    assert lean.history.total.shape == (8, 1) and full.history.total.shape == (8, 21)
    assert lean.xi.dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(lean.xi), np.asarray(full.xi))
    np.testing.assert_array_equal(np.asarray(lean.residual.total), np.asarray(full.residual.total))
    np.testing.assert_array_equal(np.asarray(lean.dual.obstacle_x), np.asarray(full.dual.obstacle_x))


def test_creeping_speed_is_not_a_violation():
    rx, ry = velocity_residual(jnp.array([5e-7, 0.0]), jnp.array([0.0, 0.0]), 0.0, 30.0)
    assert float(jnp.max(jnp.abs(rx))) == 0.0 and float(jnp.max(jnp.abs(ry))) == 0.0
    rx, _ = velocity_residual(jnp.array([0.0]), jnp.array([0.0]), 0.5, 30.0)
    assert float(rx[0]) == pytest.approx(-0.5)  # below v_min: pushed to v_min along +x


def test_penalty_grows_geometrically_over_the_ramp(x64, easy_scene):
    """rho_growth (s0, s1): s_k = s0 (s1 / s0)^(k / ramp), then s1; equal values keep rho
    fixed, and a fixed run at s equals a run of the scaled config."""
    solver = ProjectionSolver(ProjectionConfig().updated(iterations=10, rho_growth=(0.1, 10.0)))
    s = [float(solver.penalty_factor(k, 10, jnp.float64)) for k in (0, 5, 10, 20)]
    np.testing.assert_allclose(s, [0.1, 1.0, 10.0, 10.0], rtol=1e-12)
    xs = BehaviouralQP().solve(jnp.asarray(CONVERGING[0]), jnp.asarray(easy_scene.ego))
    fixed = ProjectionSolver(ProjectionConfig().updated(iterations=20, rho_growth=(3.0, 3.0))).run(xs, easy_scene)
    scaled = ProjectionSolver(ProjectionConfig().updated(iterations=20, rho_growth=(1.0, 1.0)).scaled(3.0)).run(xs, easy_scene)
    np.testing.assert_allclose(fixed.xi, scaled.xi, rtol=1e-9, atol=1e-9)
    with pytest.raises(ValueError, match="rho_growth"):
        ProjectionConfig().updated(rho_growth=(1.0, -2.0))
    with pytest.raises(ValueError, match="rho_growth"):
        ProjectionConfig().updated(rho_growth=(1.0,))
    assert ProjectionConfig.from_dict({"rho_growth": [0.1, 1.0]}).admm.rho_growth == (0.1, 1.0)


def test_obstacle_penalty_uses_the_ellipse_metric(x64):
    """At a converged point next to one elliptic obstacle, the obstacle duals of each time
    sample are parallel to the ellipse's outward normal ((x - x_o)/a^2, (y - y_o)/b^2):
    the condition that makes ADMM's fixed points KKT points (v1 pointed them along p - c)."""
    scene = make_scene(lanes=(-5.0, 9.0), ego=(12.0, 0.0, 0.0, 0.0), obstacles=[(25.0, 0.0, 8.0, 0.0)])
    cfg = ProjectionConfig().updated(iterations=3000)
    solver = ProjectionSolver(cfg)
    xs = BehaviouralQP().solve(jnp.asarray([14.0, 14.0, 14.0, 14.0, 0.0, 2.0, 2.0, 2.0]), jnp.asarray(scene.ego))
    st = solver.run(xs, scene)
    assert float(st.residual.total) <= tolerances_for("float64").projection_residual
    from diffproj.basis import make_basis

    basis = make_basis()
    x, y = basis.W @ np.asarray(st.xi[:11]), basis.W @ np.asarray(st.xi[11:])
    ox, oy = 25.0 + 8.0 * basis.t, 0.0 * basis.t
    yx, yy = np.asarray(st.dual.obstacle_x[0]), np.asarray(st.dual.obstacle_y[0])
    active = np.hypot(yx, yy) > 1e-3 * np.max(np.hypot(yx, yy))
    assert active.sum() >= 1
    nx, ny = (x - ox) / cfg.problem.ellipse_a**2, (y - oy) / cfg.problem.ellipse_b**2
    yx, yy, nx, ny = yx[active], yy[active], nx[active], ny[active]
    cross = (yx * ny - yy * nx) / (np.hypot(yx, yy) * np.hypot(nx, ny))
    assert np.max(np.abs(cross)) < 1e-3
    # the duals push away from the obstacle: -y is along the outward normal
    assert np.all(yx * nx + yy * ny < 0)


def test_solve_stops_on_tolerance_with_a_status(x64, easy_scene, dense_scene):
    """solve(): converged samples meet both tolerances and report the iterations they used;
    a cap that is too small reports ITERATION_LIMIT."""
    from diffproj.projection import SolveStatus

    solver = ProjectionSolver(ProjectionConfig().updated(iterations=300))
    xs = BehaviouralQP().solve(jnp.asarray(CONVERGING), jnp.asarray(easy_scene.ego))
    out = jax.jit(jax.vmap(lambda x: solver.solve(x, easy_scene, max_iterations=3000)))(xs)
    tol = tolerances_for("float64")
    assert np.all(np.asarray(out.status) == int(SolveStatus.CONVERGED))
    assert np.all(np.asarray(out.residual.total) <= tol.projection_residual)
    assert np.all(np.asarray(out.step) <= tol.projection_step)
    its = np.asarray(out.iterations)
    assert np.all((its > 0) & (its < 3000))
    # the answer is the run's iterate after the same number of iterations
    ref = solver.run(xs[0], easy_scene, iterations=int(its[0]), state=solver.init(xs[0], easy_scene))
    np.testing.assert_allclose(out.xi[0], ref.xi, rtol=1e-10, atol=1e-10)
    capped = jax.vmap(lambda x: solver.solve(x, easy_scene, max_iterations=3))(xs)
    assert np.all(np.asarray(capped.status) == int(SolveStatus.ITERATION_LIMIT))
    assert np.all(np.asarray(capped.iterations) == 3)
