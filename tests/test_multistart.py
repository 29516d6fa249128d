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
    from reference.scoring import SUITE_REFERENCES, ReferenceStore, drawn_behaviours, scene_references
    from reference.suite import builtin_suite
    from verify import tolerances_reference as TOL

    spec = next(s for s in builtin_suite(samples_per_scene=4) if s.name == "2-lane-sparse-05")
    cfg = ProjectionConfig().updated(iterations=1000)
    scene = spec.scene
    xs = _anchors(scene, drawn_behaviours(spec, 4, 0))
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


WEAVE_SCENE = "drive-4l-d1.5-s2000-k20"  # docs/figures/random_scenes_seed2000.json


def _weave_scene():
    """(scene, compare's stored record of it, the figures folder) for WEAVE_SCENE."""
    import json
    from pathlib import Path

    from diffproj.scene_json import load_scenes

    figures = Path(__file__).resolve().parent.parent / "docs" / "figures"
    spec = next(s for s in load_scenes(str(figures / "random_scenes_seed2000.json")).specs if s.name == WEAVE_SCENE)
    records = (json.loads(line) for line in (figures / "compare_random_seed2000.jsonl").read_text().splitlines())
    return spec.scene, next(r for r in records if r["scene"] == WEAVE_SCENE), figures


@pytest.fixture(scope="module")
def four_lane_weave():
    """WEAVE_SCENE: a four-lane snapshot where the reference of sample 1 weaves across three
    lanes and passes the cars at up to 28.9 m/s, and where ``polish_batch`` without its extend
    stage ends 1.580-3.383 x the independent reference on samples 1-3. Returns (cfg, scene,
    anchors, references, polish_batch answers at its defaults)."""
    from reference.scoring import ReferenceStore, scene_references
    from verify import tolerances_reference as TOL

    scene, rec, figures = _weave_scene()
    cfg = ProjectionConfig().updated(iterations=1000)
    xs = _anchors(scene, np.asarray([s["behaviour"] for s in rec["samples"]], np.float64))
    store = ReferenceStore(None, seeds=(figures / "random_references_seed2000.jsonl",))
    with jax.enable_x64(True):
        refs = scene_references(xs, scene, cfg, obstacle_free=False, store=store,
                                max_wall_time_s=TOL.IPOPT_MAX_WALL_TIME_S, max_iter=TOL.IPOPT_MAX_ITER)
        assert store.reused >= 4 and all(r.solved for r in refs)  # stored, nothing solved here
        many = polish_batch(ProjectionSolver(cfg), xs, scene)
    return cfg, scene, xs, refs, np.asarray(many.xi)


def _verdicts(cfg, scene, xs, refs, answers):
    out = []
    for j, x in enumerate(xs):
        v = judge(answers[j], scene, cfg, xi_star=x)
        out.append((v.feasible, v.objective / refs[j].objective))
    return out


@pytest.mark.slow  # four samples of a four-lane snapshot at 1000 iterations: about 1.5 min on one core
def test_four_lane_weave_level_reached(four_lane_weave):
    """At its defaults (the extend stage on) ``polish_batch`` is feasible by the judge on 4 of 4
    and within 1.05 x the reference on 2 of 4, measured (1.000 / 1.004 / 1.091 / 1.079 x, the
    weaving sample 1 included; under JAX's own XLA flags, without ``configure_cpu``, samples 2
    and 3 end at 1.000 / 1.021 x: rounding decides them). Asserted: 2 within 1.05 x and none
    above 1.25 x (without the extend stage 3.383 x, the test below)."""
    cfg, scene, xs, refs, answers = four_lane_weave
    verdicts = _verdicts(cfg, scene, xs, refs, answers)
    assert all(f for f, _ in verdicts), verdicts
    assert sum(f and r <= 1.05 for f, r in verdicts) >= 2, verdicts
    assert max(r for _, r in verdicts) <= 1.25, verdicts


@pytest.mark.slow  # the same batch without the extend stage: about 40 s on one core
def test_four_lane_weave_needs_the_extend_stage(four_lane_weave):
    """The test above can fail on this scene: with ``extend_rows=0`` the 16-step polishes stop
    short on samples 1-3 (1.000 / 3.383 / 1.580 / 2.232 x, measured); at most 2 of 4 within
    1.05 x and sample 1 above 2 x asserted, and feasible on 4 of 4 (what is missing is the
    optimum, not a feasible point)."""
    cfg, scene, xs, refs, _ = four_lane_weave
    with jax.enable_x64(True):
        short = polish_batch(ProjectionSolver(cfg), xs, scene, extend_rows=0)
    verdicts = _verdicts(cfg, scene, xs, refs, np.asarray(short.xi))
    assert all(f for f, _ in verdicts), verdicts
    assert sum(f and r <= 1.05 for f, r in verdicts) <= 2, verdicts
    assert verdicts[1][1] > 2.0, verdicts


COUNTS = [("polish_steps", 1), ("qp_iterations", 1), ("extend_rows", 0), ("extend_steps", 1)]  # (key, least value)


@pytest.mark.parametrize("key, least", COUNTS)
@pytest.mark.parametrize("below", [1, 4])
def test_polish_counts_below_their_least_are_refused(key, least, below):
    """A count below its least value is refused before any work, naming it."""
    _refused(key, least - below, least)


@pytest.mark.parametrize("key, least", COUNTS)
@pytest.mark.parametrize("value", [2.5, True, "8", None])
def test_polish_counts_must_be_integers(key, least, value):
    _refused(key, value, least)


def _refused(key, value, least):
    scene = make_scene(lanes=(-1.0, 5.0), ego=(12.0, 0.0, 0.0, 0.0), obstacles=[(20.0, 0.0, 6.0, 0.0)])
    solver = ProjectionSolver(ProjectionConfig().updated(iterations=10))
    xs = np.zeros((1, 22))  # one anchor of the default basis (2 x 11 coefficients)
    with pytest.raises(ValueError, match=f"polish_batch: {key} must be an integer >= {least}, got"):
        polish_batch(solver, xs, scene, **{key: value})


def test_polish_keeps_the_weaving_reference():
    """What the short polishes miss is reaching the reference, not the model: the stored reference
    of WEAVE_SCENE sample 1 is feasible for diffproj's own constraints, and the
    polish started there keeps its objective (1e-6 relative) and stays feasible (judge)."""
    import json

    from diffproj.projection.polish import polish

    scene, rec, figures = _weave_scene()
    sample = rec["samples"][1]
    target = sample["reference_objective"]
    stored = (json.loads(line) for line in (figures / "random_references_seed2000.jsonl").read_text().splitlines())
    ref = next(r for r in stored if abs(r.get("objective", 0.0) - target) <= 1e-9 * target)
    cfg = ProjectionConfig().updated(iterations=1000)
    xs = _anchors(scene, np.asarray([sample["behaviour"]], np.float64))[0]
    xr = np.asarray(ref["xi"], np.float64)
    assert judge(xr, scene, cfg, xi_star=xs).feasible
    with jax.enable_x64(True):
        solver = ProjectionSolver(cfg)
        res = solver.residuals(jnp.asarray(xr), scene.astype(jnp.float64))
        assert float(res.total) <= 1e-6  # m: diffproj's residual at the reference (4.6e-8 measured)
        out = polish(solver, jnp.asarray(xs), scene.astype(jnp.float64), jnp.asarray(xr[None]), elastic_penalty=1e9)
    v = judge(np.asarray(out.xi), scene, cfg, xi_star=xs)
    assert v.feasible
    assert abs(v.objective - target) <= 1e-6 * target, (v.objective, target)
