"""``diffproj.multistart.polish_batch``: the batch polished from its siblings and a plan grid
is never worse than each sample polished on its own, and it finds the better side of the
cars where the own polish does not (judged by verify/judge.py against the own answers and
the shipped independent references)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffproj.config import ProjectionConfig
from diffproj.multistart import lane_offsets, polish_batch, start_inputs
from diffproj.projection import ProjectionSolver
from diffproj.projection.polish import run_polished
from diffproj.qp import BehaviouralQP
from diffproj.scene import make_scene
from verify.judge import judge


def _anchors(scene, P):
    with jax.enable_x64(True):
        return np.asarray(BehaviouralQP().solve(jnp.asarray(P, jnp.float64), jnp.asarray(scene.ego, jnp.float64)))


def test_plan_grid_offsets_and_speeds():
    np.testing.assert_allclose(lane_offsets((-5.0, 7.0)), [0.0, -4.0, 4.0])  # centres -4, 0, 4; 0 once
    np.testing.assert_allclose(lane_offsets((-1.0, 1.0)), [0.0])  # one lane, the ego at its centre
    np.testing.assert_allclose(lane_offsets((-0.5, 1.5)), [0.0, 0.5])  # narrower than a lane: its middle
    scene = make_scene(lanes=(-5.0, 7.0), ego=(12.0, 0.0, 0.0, 0.0), v_des=40.0)
    p = start_inputs(scene, v_max=30.0)
    speeds, offsets = p[:, :4], p[:, 4:]
    assert set(np.round(speeds[:, 0], 9)) == {0.0, 6.0, 12.0, 30.0}  # stop, v0 / 2, v0, v_des clipped to v_max
    assert set(offsets[:, 0]) == {0.0, -4.0, 4.0}
    assert p.shape == (12, 8) and np.all(speeds == speeds[:, :1]) and np.all(offsets == offsets[:, :1])


@pytest.fixture(scope="module")
def car_ahead():
    """Two lanes, a slower car 20 m ahead in the ego's lane; three anchors: one drives into
    the car, one passes it on the left, one brakes behind it."""
    cfg = ProjectionConfig().updated(iterations=60)
    scene = make_scene(lanes=(-1.0, 5.0), ego=(12.0, 0.0, 0.0, 0.0),
                       obstacles=[(20.0, 0.0, 6.0, 0.0)], v_des=20.0)
    P = np.array([[14.0] * 4 + [0.0] * 4, [16.0] * 4 + [0.0, 2.0, 4.0, 4.0], [4.0] * 4 + [0.0] * 4])
    return cfg, scene, _anchors(scene, P)


@pytest.mark.slow  # compiling the polish over 20 starts x 3 samples: 80 s on the 2-core VM
def test_never_worse_than_each_sample_on_its_own(car_ahead):
    """For every sample: feasible (judge) whenever its own polish is, and then with an objective
    no higher (1e-9 relative: the own answer is one of its starts and the polish never
    increases the objective from a feasible start)."""
    cfg, scene, xs = car_ahead
    solver = ProjectionSolver(cfg)
    with jax.enable_x64(True):
        own = jax.vmap(lambda x: run_polished(solver, x, scene.astype(jnp.float64))[0])(jnp.asarray(xs))
        many = polish_batch(solver, xs, scene)
    assert many.xi.shape == xs.shape
    feasible_many = 0
    for j, x in enumerate(xs):
        a = judge(np.asarray(own.xi[j]), scene, cfg, xi_star=x)
        b = judge(np.asarray(many.xi[j]), scene, cfg, xi_star=x)
        if a.feasible:
            assert b.feasible, j
            assert b.objective <= a.objective * (1 + 1e-9) + 1e-9, (j, a.objective, b.objective)
        feasible_many += b.feasible
    assert feasible_many == len(xs)


@pytest.mark.slow  # four samples of a 2-lane suite scene at 1000 iterations: 90 s on the 2-core VM
def test_finds_the_better_side_where_the_own_polish_does_not():
    """2-lane-sparse-05 of the built-in suite: each sample polished on its own ends 1.05-1.35 x
    its shipped independent reference (4 of 4 above 1.05 x, measured); ``polish_batch`` must
    bring at least 3 of the 4 within 1.05 x, feasible by the judge."""
    from reference.scoring import SUITE_REFERENCES, ReferenceStore, _behaviours_for, scene_references
    from reference.suite import builtin_suite
    from verify import tolerances_reference as TOL

    spec = next(s for s in builtin_suite(samples_per_scene=4) if s.name == "2-lane-sparse-05")
    cfg = ProjectionConfig().updated(iterations=1000)
    scene = spec.scene
    xs = _anchors(scene, _behaviours_for(spec, 4, 0))
    store = ReferenceStore(None, seeds=(SUITE_REFERENCES,))
    with jax.enable_x64(True):
        refs = scene_references(xs, scene, cfg, obstacle_free=False, store=store,
                                max_wall_time_s=TOL.IPOPT_MAX_WALL_TIME_S, max_iter=TOL.IPOPT_MAX_ITER)
        assert store.reused >= 4 and all(r.solved for r in refs)  # shipped, nothing solved here
        solver = ProjectionSolver(cfg)
        own = jax.vmap(lambda x: run_polished(solver, x, scene.astype(jnp.float64))[0])(jnp.asarray(xs))
        many = polish_batch(solver, xs, scene)

    def within(xi, j):
        v = judge(np.asarray(xi), scene, cfg, xi_star=xs[j])
        return v.feasible and v.objective <= 1.05 * refs[j].objective

    assert sum(within(own.xi[j], j) for j in range(4)) <= 1  # the own polish misses them
    assert sum(within(many.xi[j], j) for j in range(4)) >= 3
