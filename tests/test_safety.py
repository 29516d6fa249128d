"""The safe planning step: safety candidates, the predicted-contact test, the selection rule,
and scripted highway-env scenes in which the planning step must not collide.

Contact checks in these tests evaluate the chosen Bernstein plan from the polynomial's own
formula (``_positions``), not through diffproj's basis, and the scripted cars' motion from
their own constant-velocity formula."""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest

from diffproj.config import PlannerConfig, ProjectionConfig, SafetyConfig, SelectionConfig
from diffproj.planner import Planner
from diffproj.safety import SAFETY_KINDS, first_contact_time, lane_centres, lead_vehicle, safety_behaviours
from diffproj.scene import make_scene
from diffproj.selection import dangers, select

HORIZON = 15.0


def _positions(xi, t):
    """(x, y) of Bernstein coefficients xi (2n,) at times t, from the polynomial's definition."""
    xi = np.asarray(xi, dtype=np.float64)
    n = xi.size // 2
    s = np.asarray(t, dtype=np.float64) / HORIZON
    rows = np.stack([math.comb(n - 1, i) * s ** i * (1 - s) ** (n - 1 - i) for i in range(n)], axis=1)
    return rows @ xi[:n], rows @ xi[n:]


def _min_clearance(xi, obstacles, t_max=HORIZON, length=5.0, width=2.0):
    """Least over t in [0, t_max] and the cars of max(|dx| - length, |dy| - width): < 0 means two
    5 m x 2 m bodies overlap; cars move at constant velocity from ``obstacles`` rows [x, y, vx, vy]."""
    t = np.linspace(0.0, t_max, 1501)
    x, y = _positions(xi, t)
    worst = np.inf
    for ox, oy, vx, vy in obstacles:
        gap = np.maximum(np.abs(x - (ox + vx * t)) - length, np.abs(y - (oy + vy * t)) - width)
        worst = min(worst, float(gap.min()))
    return worst


def test_lane_centres_from_the_bounds():
    # four 4 m lanes, the ego centre kept 1 m inside the edges: bounds [-1, 13] in world y
    np.testing.assert_allclose(lane_centres((-1.0 - 4.0, 13.0 - 4.0)), [-4.0, 0.0, 4.0, 8.0])
    np.testing.assert_allclose(lane_centres((-1.0, 5.0)), [0.0, 4.0])


def test_safety_candidates_follow_the_car_ahead_and_stop():
    scene = make_scene(lanes=(-5.0, 9.0), ego=(8.0, 0.0, 0.0, 0.0), v_des=20.0, obstacles=[
        (-12.0, 0.0, 9.0, 0.0),  # behind: not followed
        (30.0, 0.2, 3.0, 0.0),  # ahead in the ego's lane
        (15.0, 4.0, 2.0, 0.0),  # ahead in the next lane
    ])
    assert lead_vehicle(scene, 0.0) == 1
    p = safety_behaviours(scene)
    assert p.shape == (SafetyConfig.count, 8) and len(SAFETY_KINDS) == SafetyConfig.count
    np.testing.assert_allclose(p[:, 0], [3.0, 0.0, 0.0])  # 3 m/s, 3 - 3 = 0, stop
    np.testing.assert_allclose(p[:, 4:], 0.0)  # the current lane's centre
    empty = make_scene(lanes=(-5.0, 9.0), ego=(25.0, 0.0, 0.0, 0.0), v_des=20.0, obstacles=[])
    np.testing.assert_allclose(safety_behaviours(empty)[:, 0], [20.0, 17.0, 0.0])  # no car: v_des at most


def test_first_contact_time_numpy_and_jax_agree_with_the_formula():
    t = np.linspace(0.0, HORIZON, 101)
    x, y = np.zeros((1, t.size)), np.zeros((1, t.size))  # the ego stands still
    obstacles = np.array([[20.0, 0.5, -2.0, 0.0], [0.0, 8.0, 0.0, 0.0]])
    mask = np.array([1.0, 1.0])
    config = SelectionConfig(contact_length=5.0, contact_width=2.0, contact_margin=0.25, contact_horizon=15.0)
    # the first car's centre is within 5.25 m from t = (20 - 5.25) / 2 = 7.375 s on
    expected = t[t > 7.375][0]
    got = first_contact_time(x, y, t, obstacles, mask, config)
    assert got.shape == (1,) and got[0] == pytest.approx(expected)
    got_jax = first_contact_time(jnp.asarray(x), jnp.asarray(y), jnp.asarray(t), jnp.asarray(obstacles),
                                 jnp.asarray(mask), config)
    assert float(got_jax[0]) == pytest.approx(expected)
    assert np.isinf(first_contact_time(x, y, t, obstacles, np.zeros(2), config)[0])  # masked: never
    later = config.replace(contact_horizon=7.0)  # a contact from the horizon on counts as none
    assert np.isinf(first_contact_time(x, y, t, obstacles, mask, later)[0])


def _straight(speeds):
    n = 11
    ramp = np.arange(n) / (n - 1) * HORIZON
    xi = np.zeros((len(speeds), 2 * n))
    for i, v in enumerate(speeds):
        xi[i, :n] = v * ramp
    return xi


def test_safe_rule_never_trades_a_violation_for_speed():
    scene = make_scene(lanes=(-1.0, 5.0), ego=(10.0, 0.0, 0.0, 0.0), v_des=20.0,
                       obstacles=[(30.0, 0.0, 5.0, 0.0)])
    xi = _straight([5.0, 20.0, 30.0])
    residual = np.array([0.0, 0.02, 0.5])  # only the slow one is feasible
    safe = select(jnp.asarray(xi), jnp.asarray(residual), jnp.asarray(20.0), SelectionConfig(), scene=scene)
    assert int(safe.index) == 0
    old = select(jnp.asarray(xi), jnp.asarray(residual), jnp.asarray(20.0), SelectionConfig(rule="meta-cost"))
    assert int(old.index) == 1  # the published rule: 0.02 m of violation bought by 15 m/s of speed
    # none feasible: the latest predicted contact wins, whatever its residual
    # (5 m/s stays behind the car at 5 m/s; 20 and 30 m/s come within 5.25 m of it at 1.65 s and 1 s)
    residual = np.array([3.0, 0.02, 0.5])
    pick = select(jnp.asarray(xi), jnp.asarray(residual), jnp.asarray(20.0), SelectionConfig(), scene=scene)
    assert int(pick.index) == 0
    # a NaN sample is never chosen
    residual = np.array([np.nan, 0.02, 0.5])
    pick = select(jnp.asarray(xi), jnp.asarray(residual), jnp.asarray(20.0), SelectionConfig(), scene=scene)
    assert int(pick.index) == 1
    with pytest.raises(ValueError, match="needs the scene"):
        select(jnp.asarray(xi), jnp.asarray(residual), jnp.asarray(20.0), SelectionConfig())


def test_safe_rule_prefers_feasible_plans_that_keep_the_clearance():
    # a car keeping pace 2.9 m to the left: both plans are feasible and equally fast; the one
    # 1 m further right keeps 1.9 m between the bodies, the other 0.9 m
    scene = make_scene(lanes=(-3.0, 5.0), ego=(10.0, 0.0, 0.0, 0.0), v_des=20.0,
                       obstacles=[(0.0, 2.9, 10.0, 0.0)])
    xi = _straight([10.0, 10.0])
    xi[1, 11:] = -1.0
    residual = jnp.zeros(2)
    _, near = dangers(jnp.asarray(xi), scene, SelectionConfig())
    np.testing.assert_allclose(np.asarray(near), [0.9, 1.9], atol=1e-5)
    plain = select(jnp.asarray(xi), residual, jnp.asarray(20.0), SelectionConfig(), scene=scene)
    assert int(plain.index) == 0  # equal meta-costs: the first
    clear = select(jnp.asarray(xi), residual, jnp.asarray(20.0), SelectionConfig(clearance=1.5), scene=scene)
    assert int(clear.index) == 1
    # when no feasible plan keeps it, the preference is dropped, not the feasibility
    far = select(jnp.asarray(xi), residual, jnp.asarray(20.0), SelectionConfig(clearance=5.0), scene=scene)
    assert int(far.index) == 0
    infeasible = select(jnp.asarray(xi), jnp.asarray([0.0, 0.5]), jnp.asarray(20.0), SelectionConfig(clearance=1.5),
                        scene=scene)
    assert int(infeasible.index) == 0


def test_place_rows_puts_the_safety_candidates_before_the_warm_start():
    planner = Planner(PlannerConfig())
    scene = make_scene(lanes=(-1.0, 5.0), ego=(10.0, 0.0, 0.0, 0.0), obstacles=[(30.0, 0.0, 3.0, 0.0)])
    xi = jnp.asarray(np.random.default_rng(0).normal(size=(8, 22)))
    lam = jnp.ones((8, 22))
    last = jnp.full(22, 7.0)
    safety = jnp.asarray(safety_behaviours(scene))
    out, lam_out = planner.place_rows(scene, xi, lam0=lam, last_anchor=last, safety=safety)
    np.testing.assert_array_equal(np.asarray(out[:4]), np.asarray(xi[:4]))
    np.testing.assert_array_equal(np.asarray(out[7]), np.asarray(last))
    np.testing.assert_allclose(np.asarray(out[4:7]), np.asarray(planner.behaviour_anchors(scene, safety, clip=True)))
    np.testing.assert_array_equal(np.asarray(lam_out[4:]), 0.0)
    np.testing.assert_array_equal(np.asarray(lam_out[:4]), 1.0)
    small, _ = planner.place_rows(scene, xi[:4], safety=safety)  # too small a batch: left out
    np.testing.assert_array_equal(np.asarray(small), np.asarray(xi[:4]))


# Scripted scenes on a two-lane road (lane bounds [-1, 5] m around the ego in lane 0): the
# planning step must choose a plan that keeps the bodies apart from cars that really move as
# predicted. The grid is small (64 samples, 40 iterations) to keep the test cheap.
SCRIPTED = {
    # a car stands 25 m ahead in the ego's lane; the other lane is blocked by a car beside
    "stopped car ahead": ((10.0, 0.0, 0.0, 0.0), [(25.0, 0.0, 0.0, 0.0), (0.0, 4.0, 10.0, 0.0),
                                                  (12.0, 4.0, 10.0, 0.0), (-12.0, 4.0, 10.0, 0.0)]),
    # a queue at 3 m/s in both lanes; the ego comes up at 8 m/s
    "queue at 3 m/s": ((8.0, 0.0, 0.0, 0.0), [(14.0, 0.0, 3.0, 0.0), (26.0, 0.0, 3.0, 0.0),
                                              (4.0, 4.0, 3.0, 0.0), (16.0, 4.0, 3.0, 0.0), (-8.0, 4.0, 3.0, 0.0)]),
    # a slower car in the next lane, just ahead, moves into the ego's lane
    "car cutting in": ((10.0, 0.0, 0.0, 0.0), [(9.0, 4.0, 7.0, -1.0), (40.0, 0.0, 10.0, 0.0)]),
}


@pytest.mark.parametrize("name", list(SCRIPTED))
def test_planning_step_picks_a_collision_free_plan_in_scripted_scenes(name):
    from diffproj.planners.base import StepContext
    from diffproj.planners.grid import GridPlanner

    ego, cars = SCRIPTED[name]
    scene = make_scene(lanes=(-1.0, 5.0), ego=ego, obstacles=cars, v_des=20.0)
    config = PlannerConfig(projection=ProjectionConfig().updated(iterations=40, ellipse_a=7.5, ellipse_b=3.25))
    planner = GridPlanner(config, 64)
    planner.reset(0)
    out = planner.plan(scene, StepContext(step=0, dt=0.2, displacement=np.zeros(2)))
    clearance = _min_clearance(out.xi, cars)
    assert clearance > 0.0, (name, out.info, clearance)
    # the chosen plan's start is the ego's: x(0) = y(0) = 0, xd(0) = v
    x, _ = _positions(out.xi, np.array([0.0, 1e-4]))
    assert abs(x[0]) < 1e-3 and (x[1] - x[0]) / 1e-4 == pytest.approx(ego[0], abs=0.05)


def test_published_step_drives_into_the_queue():
    """The queue scene with the published step (grid v_des +- 16 m/s, meta-cost rule, no safety
    candidates): no sample is feasible (none drives as slowly as the queue) and its choice runs
    into the queue, so the scripted scene does separate the two steps."""
    from diffproj.planners.base import StepContext
    from diffproj.planners.grid import GridConfig, GridPlanner

    ego, cars = SCRIPTED["queue at 3 m/s"]
    scene = make_scene(lanes=(-1.0, 5.0), ego=ego, obstacles=cars, v_des=20.0)
    config = PlannerConfig(projection=ProjectionConfig().updated(iterations=40, ellipse_a=7.5, ellipse_b=3.25),
                           selection=SelectionConfig(rule="meta-cost"), safety=SafetyConfig(candidates=False))
    planner = GridPlanner(config, 64, grid=GridConfig(sampler="published"))
    planner.reset(0)
    out = planner.plan(scene, StepContext(step=0, dt=0.2, displacement=np.zeros(2)))
    assert out.info["feasible"] == 0 and _min_clearance(out.xi, cars) < 0.0


class _Scripted:
    """A planner that drives a fixed behavioural input through the behavioural QP every step
    (no projection): the episode tests script what the ego does."""

    name = "scripted"
    drives_itself = False

    def __init__(self, speed: float, offset: float):
        from diffproj.config import PlannerConfig

        self.config = PlannerConfig()
        self.speed, self.offset = speed, offset

    def reset(self, seed):
        pass

    def plan(self, scene, context):
        from diffproj.behaviour import constant_behaviour
        from diffproj.planners.base import PlanOutput
        from diffproj.qp import BehaviouralQP

        p = constant_behaviour([self.speed], [self.offset])
        xi = np.asarray(BehaviouralQP().solve(p, np.asarray(scene.ego, np.float64)), np.float64)[0]
        return PlanOutput(xi=xi, candidates=None, residual=0.0, info={})


def _place(cars):
    """``on_reset`` for run_episode: an empty four-lane road, the ego at x = 100 m in lane 1
    (y = 4 m) at 10 m/s, and ``cars`` (x, y, speed) holding their speed."""
    from highway_env.vehicle.kinematics import Vehicle

    from diffproj.sim.env import number_vehicles

    def setup(env):
        base = env.unwrapped
        ego = base.vehicle
        ego.position, ego.heading, ego.speed = np.array([100.0, 4.0]), 0.0, 10.0
        ego.on_state_update()
        for x, y, speed in cars:
            v = Vehicle(base.road, np.array([x, y], dtype=float), 0.0, speed)
            v.action = {"acceleration": 0.0, "steering": 0.0}
            base.road.vehicles.append(v)
        number_vehicles(base.road)

    return setup


def test_episode_with_a_scripted_crash_records_the_step_cause_and_forensic():
    from diffproj.sim.config import SimConfig
    from diffproj.sim.episode import run_episode

    sim = SimConfig(vehicles_count=0, duration=5.0)
    # a car stands 30 m ahead (centre to centre) in the ego's lane; the ego holds 10 m/s: the
    # 5 m bodies touch after (30 - 5) / 10 = 2.5 s, i.e. in planning step 12 (2.4-2.6 s at 5 Hz)
    record = run_episode(_Scripted(10.0, 0.0), sim, 0, on_reset=_place([(130.0, 4.0, 0.0)]))
    assert record["collided"] and record["collision_step"] == 12
    assert record["collision_cause"] == "into_crashed_or_stopped" and record["collision"]["other"]["id"] == 1
    assert not record["off_road"] and record["steps"] == 13
    trace = record["forensic"]
    assert [e["step"] for e in trace] == list(range(3, 13))  # the last 2 s
    assert all(e["neighbours"][0]["id"] == 1 for e in trace)
    from diffproj.sim.forensic import collision_rows

    rows = collision_rows(record)
    assert rows["summary"]["cause"] == "into_crashed_or_stopped" and rows["summary"]["steps_traced"] == 10
    assert rows["summary"]["max_prediction_error"] < 0.1  # the car stood still, as predicted
    assert rows["summary"]["hit_car_seen_early"] is True
    # the scripted planner claims residual 0, the prediction was right and the centres come within
    # the default 6 m ellipse only at the contact: nothing the forensic can blame
    assert rows["summary"]["infeasible_start_steps"] == 0 and rows["summary"]["category"] == "feasible_plans_only"


def test_episode_that_leaves_the_road_is_flagged_off_road():
    from diffproj.sim.config import SimConfig
    from diffproj.sim.episode import run_episode

    sim = SimConfig(vehicles_count=0, duration=4.0)
    # steer towards y = -9 m from lane 1 (the road's lower edge is at y = -2 m)
    record = run_episode(_Scripted(10.0, -9.0), sim, 0, on_reset=_place([]))
    assert not record["collided"] and record["forensic"] is None
    assert record["off_road"] and 0 < record["off_road_steps"] < record["steps"] == 20
    # the ego centre's lower bound is y = -1 m (the edge plus half the 2 m width)
    below = sum(4.0 + y < -1.0 - sim.off_road_tolerance for y in record["lateral"])
    assert record["off_road_steps"] == below


def test_report_collisions_prints_what_preceded_a_scripted_crash(tmp_path, capsys):
    import json

    from diffproj.cli import main
    from diffproj.sim.config import SimConfig
    from diffproj.sim.episode import run_episode

    record = run_episode(_Scripted(10.0, 0.0), SimConfig(vehicles_count=0, duration=5.0), 0,
                         on_reset=_place([(130.0, 4.0, 0.0)]))
    safe = run_episode(_Scripted(10.0, 0.0), SimConfig(vehicles_count=0, duration=1.0), 1, on_reset=_place([]))
    with open(tmp_path / "episodes.jsonl", "w") as f:
        for r in (record, safe):
            f.write(json.dumps(r | {"planner": "scripted", "lanes": 4, "density": 1.0}) + "\n")
    assert main(["report", "--collisions", str(tmp_path)]) == 0
    text = capsys.readouterr().out
    assert "Collisions: 1" in text and "seed=0 step=12 cause=into_crashed_or_stopped" in text
    data = json.loads((tmp_path / "collisions.json").read_text())
    (counts,) = data["step_counts"]
    assert counts["episodes"] == 2 and counts["planned_steps"] == 13 + 5
    assert counts["driven_infeasible_steps"] == 0  # the scripted planner reports residual 0
    assert [r["step"] for r in data["collisions"][0]["steps"]] == list(range(3, 13))
    assert main(["report", "--collisions", str(tmp_path / "missing")]) == 2


def test_obstacle_slots_rank_a_stopped_car_ahead_before_a_car_keeping_pace():
    from diffproj.sim.config import SimConfig
    from diffproj.sim.observe import rank_vehicles

    rel = np.array([[12.0, 4.0], [60.0, 0.0], [-30.0, 0.0]])  # beside-ish, stopped far ahead, behind
    vel = np.array([[20.0, 0.0], [0.0, 0.0], [20.0, 0.0]])
    ego = np.array([20.0, 0.0])
    # at 20 m/s the ego is 4 m from the standing car within 3 s; the others keep their distance
    assert list(rank_vehicles(rel, vel, ego, SimConfig(), (10.3, 3.25))) == [1, 0, 2]
    assert list(rank_vehicles(rel, vel, ego, SimConfig(obstacle_ranking="distance"))) == [0, 2, 1]


def test_braking_prediction_puts_a_braking_car_where_it_will_stand():
    from diffproj.sim.config import SimConfig
    from diffproj.sim.observe import Predictor

    sim = SimConfig(prediction="braking", braking_horizon=2.0, braking_threshold=0.5)
    predict = Predictor(sim, 0.2)
    np.testing.assert_allclose(predict(7, [10.0, 0.3]), [10.0, 0.3])  # first sight: as observed
    # 10 -> 8.8 m/s in 0.2 s is -6 m/s^2: it stands after 8.8 / 6 s, 8.8^2 / 12 m further on
    got = predict(7, [8.8, 0.3])
    np.testing.assert_allclose(got, [8.8 ** 2 / 12.0 / 2.0, 0.3])
    np.testing.assert_allclose(predict(7, [8.75, 0.3]), [8.75, 0.3])  # -0.25 m/s^2: not braking
    lane = Predictor(sim.replace(prediction="lane-following"), 0.2)
    np.testing.assert_allclose(lane(7, [10.0, 0.3]), [10.0, 0.0])
    both = Predictor(sim.replace(prediction="braking-lane"), 0.2)
    both(1, [10.0, 0.3])
    np.testing.assert_allclose(both(1, [8.8, 0.3]), [8.8 ** 2 / 24.0, 0.0])


def test_bench_settings_give_the_safe_or_the_published_step(capsys):
    from diffproj.cli import main
    from diffproj.sim.config import get_preset
    from diffproj.sim.settings import BenchSettings, planner_config

    safe = planner_config(BenchSettings(preset=get_preset("cpu")), 2, 3.0)
    assert safe.selection.rule == "safe" and safe.safety.candidates
    assert safe.projection.problem.ellipse_a == pytest.approx(math.sqrt(2) * 7.6) and safe.safety.bound_inset == 1.0
    assert safe.projection.problem.ellipse_b == pytest.approx(math.sqrt(2) * 2.6)
    published = BenchSettings(preset=get_preset("cpu"), step="published")
    config = planner_config(published, 2, 3.0)
    assert config.selection.rule == "meta-cost" and not config.safety.candidates
    assert config.projection.problem.ellipse_a == pytest.approx(math.sqrt(2) * 5.3)
    assert config.projection.problem.ellipse_b == pytest.approx(math.sqrt(2) * 2.3)  # the published step's 0.3 m
    sim = published.sim(2, 3.0)
    assert (sim.obstacle_ranking, sim.prediction) == ("distance", "constant-velocity")
    assert (BenchSettings(preset=get_preset("cpu")).sampler, published.sampler) == ("road", "published")
    changed = BenchSettings(preset=get_preset("cpu"), sim_changes=(("prediction", "lane-following"),))
    assert changed.sim(4, 1.5).prediction == "lane-following"
    assert changed.fingerprint() != BenchSettings(preset=get_preset("cpu")).fingerprint() != published.fingerprint()
    with pytest.raises(ValueError, match="prediction"):
        BenchSettings(preset=get_preset("cpu"), sim_changes=(("prediction", "psychic"),))
    for bad in (["--sim", "prediction=psychic"], ["--sim", "lanes=3"], ["--sim", "nonsense"], ["--step", "old"]):
        with pytest.raises(SystemExit) as exc:
            main(["bench", "--planner", "grid", *bad])
        assert exc.value.code == 2
    capsys.readouterr()


def test_driven_steps_count_known_collisions_only_where_the_batch_says():
    from diffproj.bench.summary import driven_steps

    grid = {"residual": [0.0, 0.5, 0.5, 0.5, 2.0], "choice": ["plan", "plan", "plan", "brake", "plan"],
            "feasible_samples": [3, 4, 0, 0, 0], "infeasible_steps": [{"step": 4}]}
    assert driven_steps([grid]) == {"planned_steps": 5, "driven_infeasible_steps": 3,
                                    "driven_infeasible_outside_starts": 2, "driven_infeasible_with_feasible_sample": 1}
    mppi = {"residual": [0.5, 0.5], "choice": ["plan", "plan"], "feasible_samples": [None, None]}
    assert driven_steps([grid, mppi])["driven_infeasible_with_feasible_sample"] is None
    idm = {"residual": [None], "choice": ["self"], "feasible_samples": [None]}
    assert driven_steps([idm])["planned_steps"] == 0
