"""Re-spaced spawn, contacts logged where highway-env flags them, collision causes from
scripted scenes, infeasible-start scoring, and the idm ego."""

from __future__ import annotations

import numpy as np
import pytest

from diffproj.sim.collisions import CAUSES, ego_collision, traffic_crash_counts
from diffproj.sim.config import SimConfig
from diffproj.sim.env import make_env, number_vehicles


def _min_gaps(road):
    """Smallest same-lane bumper gap (m) per reset."""
    lanes: dict = {}
    for v in road.vehicles:
        lanes.setdefault(v.lane_index, []).append(float(v.position[0]))
    gaps = [b - a - 5.0 for xs in lanes.values() for a, b in zip(sorted(xs), sorted(xs)[1:])]
    return min(gaps)


def test_respaced_spawn_keeps_the_gap_and_upstream_spawn_is_still_available():
    sim = SimConfig(vehicles_density=3.0)
    upstream_gaps = []
    for seed in range(4):
        env = make_env(sim, a_max=8.0, steer_max=0.6)
        env.reset(seed=seed)
        road = env.unwrapped.road
        assert _min_gaps(road) >= sim.min_spawn_gap - 1e-9  # the ego is in the sort too
        assert [v.diffproj_id for v in road.vehicles] == list(range(len(road.vehicles)))
        assert road.vehicles[0] is env.unwrapped.vehicle
        env.close()
        env = make_env(sim.replace(min_spawn_gap=0.0), a_max=8.0, steer_max=0.6)
        env.reset(seed=seed)
        upstream_gaps.append(_min_gaps(env.unwrapped.road))
        env.close()
    assert min(upstream_gaps) < 0.0  # highway-env's own spawn overlaps cars at density 3


def _scene(ego_pose, others, steer=0.0):
    """An empty 4-lane road with the ego at (x, y, speed) and ``others`` placed by hand:
    (x, y, speed, heading, acceleration m/s^2, steering rad, crashed). Plain kinematic
    vehicles hold their action; the ego is driven with a constant normalised steering."""
    from highway_env.vehicle.kinematics import Vehicle

    env = make_env(SimConfig(vehicles_count=0), a_max=8.0, steer_max=0.6)
    env.reset(seed=0)
    base = env.unwrapped
    ego = base.vehicle
    ego.position = np.array(ego_pose[:2], dtype=float)
    ego.heading, ego.speed = 0.0, float(ego_pose[2])
    ego.on_state_update()
    for x, y, speed, heading, accel, steering, crashed in others:
        v = Vehicle(base.road, np.array([x, y], dtype=float), heading, speed)
        v.action = {"acceleration": accel, "steering": steering}
        v.crashed = crashed
        base.road.vehicles.append(v)
    number_vehicles(base.road)
    for _ in range(40):
        env.step(np.array([0.0, steer], dtype=np.float32))
        if ego.crashed:
            break
    assert ego.crashed, "the scripted scene should end in a collision"
    collision = ego_collision(base.road)
    env.close()
    return collision


SCENES = {
    # a car 12 m ahead (centre to centre) brakes at 3 m/s^2; the ego holds 10 m/s
    "car braking in front": (((100.0, 4.0, 10.0), [(112.0, 4.0, 10.0, 0.0, -3.0, 0.0, False)], 0.0),
                             "ego_into_car_ahead"),
    # the ego steers into the car driving beside it in the next lane
    "forced lane change into a car": (((100.0, 4.0, 10.0), [(101.0, 8.0, 10.0, 0.0, 0.0, 0.0, False)], 0.25),
                                      "side_ego_lane_change"),
    # the car in the next lane, just ahead, cuts into the ego's lane
    "car cutting in": (((100.0, 4.0, 10.0), [(103.0, 8.0, 10.0, 0.0, 0.0, -0.15, False)], 0.0),
                       "side_other_lane_change"),
    # a faster car behind in the same lane does not brake
    "rear-ended": (((100.0, 4.0, 5.0), [(90.0, 4.0, 12.0, 0.0, 0.0, 0.0, False)], 0.0),
                   "rear_ended_by_traffic"),
    # a crashed car standing in the lane ahead
    "into a crashed car": (((100.0, 4.0, 10.0), [(115.0, 4.0, 0.0, 0.0, 0.0, 0.0, True)], 0.0),
                           "into_crashed_or_stopped"),
}


@pytest.mark.parametrize("name", list(SCENES))
def test_collision_cause_from_scripted_scenes(name):
    (ego, others, steer), expected = SCENES[name]
    c = _scene(ego, others, steer)
    assert c["cause"] == expected and c["cause"] in CAUSES
    other = c["other"]
    assert other["id"] == 1 and set(other) >= {"speed", "heading", "vx", "vy", "lane", "crashed_before",
                                                "crash_time_s", "x", "y"}
    assert set(c["ego"]) >= {"x", "y", "heading", "speed", "lane"}
    # the geometry is taken where highway-env flags the contact, before its push-apart: the
    # bodies are touching (or within one step of it), not pushed out of each other
    assert abs(c["dx"]) < 5.0 + 10.0 * 0.1 + 1e-6 and abs(c["dy"]) < 2.0 + 0.6 + 1e-6
    if expected == "into_crashed_or_stopped":
        assert other["crashed_before"] and other["crash_time_s"] == 0.0
    if expected == "ego_into_car_ahead":
        assert 1.0 < other["speed"] < 10.0 and c["dx"] > 0


def test_traffic_crashes_without_the_ego_are_counted():
    from highway_env.vehicle.kinematics import Vehicle

    env = make_env(SimConfig(vehicles_count=0), a_max=8.0, steer_max=0.6)
    env.reset(seed=0)
    base = env.unwrapped
    base.vehicle.position = np.array([0.0, 0.0])
    road = base.road
    road.vehicles += [Vehicle(road, np.array([200.0, 8.0]), 0.0, 15.0), Vehicle(road, np.array([208.0, 8.0]), 0.0, 5.0)]
    number_vehicles(road)
    for _ in range(10):
        env.step(np.zeros(2, dtype=np.float32))
    counts = traffic_crash_counts(road)
    assert counts["traffic_crashes"] == 2 and counts["traffic_crashes_without_ego"] == 2
    assert counts["traffic_crashes_first_step"] == 0 and not base.vehicle.crashed
    env.close()


def test_meta_cost_scores_match_the_projection(x64):
    from diffproj.behaviour import constant_behaviour
    from diffproj.config import PlannerConfig
    from diffproj.projection import ProjectionSolver
    from diffproj.qp import BehaviouralQP
    from diffproj.scene import make_scene
    from diffproj.selection import meta_cost
    from diffproj.sim.fallback import score_brake, score_plan

    config = PlannerConfig()
    scene = make_scene(lanes=(-1.0, 5.0), ego=(12.0, 0.0, 0.0, 0.0),
                       obstacles=[(4.0, 0.0, 6.0, 0.0), (-10.0, 4.0, 12.0, 0.0)])
    xi = np.asarray(BehaviouralQP().solve(constant_behaviour([18.0], [6.0])[0], np.asarray(scene.ego)), float)
    solver = ProjectionSolver(config.projection, config.basis, config.behaviour)
    exact = float(solver.residuals(xi, scene).total)
    mine = score_plan(xi, scene, config)
    assert mine.residual == pytest.approx(exact, rel=1e-9, abs=1e-9) and exact > 0
    assert mine.meta_cost == pytest.approx(float(meta_cost(xi[None], np.array([exact]), scene.v_des,
                                                           config.selection, config.basis)[0]), rel=1e-9)
    # a car 4 m ahead at 6 m/s: driving on at 18 m/s violates far more than braking
    assert score_brake(scene, config).meta_cost < mine.meta_cost


def test_idm_ego_meets_the_same_traffic():
    from highway_env.vehicle.behavior import IDMVehicle

    from diffproj.bench.runner import Job, run_job
    from diffproj.sim.settings import BenchSettings
    from diffproj.sim.config import Preset

    preset = Preset(name="test", sim=SimConfig(duration=2.0), batch=8, iterations=3, episodes=1)
    record = run_job(Job("idm", 4, 2.5, 7), BenchSettings(preset=preset))
    assert record["planner_settings"]["name"] == "idm" and set(record["choice"]) == {"self"}
    assert record["steps"] == 10 and record["plan_failures"] == 0 and record["mean_speed"] > 0
    assert record["respaced_vehicles"] >= 0 and record["infeasible_steps"] == []
    from diffproj.config import PlannerConfig
    from diffproj.planners import make_planner

    planner = make_planner("idm", PlannerConfig(), 1)
    env = make_env(preset.sim.replace(vehicles_density=2.5), a_max=8.0, steer_max=0.6)
    env.reset(seed=7)
    before = [tuple(v.position) for v in env.unwrapped.road.vehicles]
    ego = planner.take_over(env)
    assert isinstance(env.unwrapped.vehicle, IDMVehicle) and env.unwrapped.vehicle is ego
    assert ego.target_speed == pytest.approx(planner.target_speed)
    assert [tuple(v.position) for v in env.unwrapped.road.vehicles] == before
    env.close()
