"""Driving stack: observation builder, plan -> controls tracking, short episodes for every
planner, benchmark records (resume, torn lines), determinism."""

from __future__ import annotations

import json

import numpy as np
import pytest

from diffproj.behaviour import constant_behaviour
from diffproj.bench.records import append_record, read_records, without_timing
from diffproj.bench.runner import Job, jobs_for, run_bench, run_job
from diffproj.sim.settings import BenchSettings
from diffproj.bench.summary import summarise
from diffproj.config import PlannerConfig
from diffproj.planners import PLANNER_NAMES, make_planner
from diffproj.qp import BehaviouralQP
from diffproj.sim.config import PRESETS, Preset, SimConfig, collision_ellipse, get_preset, projection_for
from diffproj.sim.control import open_loop_commands, plan_state
from diffproj.sim.env import PROTOCOL_ENV_ID, make_env
from diffproj.sim.observe import observe

# a tiny preset for tests: 3 planning steps, small batch, few projection iterations
TINY = Preset(name="test", sim=SimConfig(duration=0.6, simulation_frequency=10, policy_frequency=5),
              batch=16, iterations=5, mppi_iterations=3, episodes=2)


def _empty_road(lanes=4, **changes):
    sim = SimConfig(lanes=lanes, vehicles_count=0, **changes)
    env = make_env(sim, a_max=8.0, steer_max=0.6)
    env.reset(seed=0)
    return env, sim


def test_protocol_env_is_registered_under_its_own_id_and_spawns_slow_traffic():
    import gymnasium

    assert PROTOCOL_ENV_ID.startswith("diffproj/") and "highway-v0" in gymnasium.registry
    sim = SimConfig(vehicles_count=12)
    env = make_env(sim, a_max=8.0, steer_max=0.6)
    env.reset(seed=3)
    base = env.unwrapped
    others = [v for v in base.road.vehicles if v is not base.vehicle]
    assert base.vehicle.speed == pytest.approx(8.0)
    assert len(others) == 12 and all(10.5 - 1e-9 <= v.speed <= 12.0 + 1e-9 for v in others)
    env.close()
    upstream = make_env(sim.replace(traffic="upstream"), a_max=8.0, steer_max=0.6)
    upstream.reset(seed=3)
    assert upstream.unwrapped.vehicle.speed == pytest.approx(25.0)  # upstream highway-v0 defaults
    upstream.close()


def test_collision_ellipse_covers_the_two_vehicle_box():
    a, b = collision_ellipse(5.0, 2.0, 0.6)
    assert (5.6 / a) ** 2 + (2.6 / b) ** 2 == pytest.approx(1.0)
    assert b < 4.0  # a car at the next lane's centre does not block the ego's lane
    proj = projection_for(SimConfig(longitudinal_margin=0.0))  # the default margin, 0.6 m
    assert (proj.problem.ellipse_a, proj.problem.ellipse_b) == pytest.approx((a, b))
    # the driving default adds 2 m to the length half-size only: a longer gap, the same width
    longer = projection_for(SimConfig())
    assert (longer.problem.ellipse_a, longer.problem.ellipse_b) == pytest.approx((2 ** 0.5 * 7.6, b))
    assert collision_ellipse(5.0, 2.0, 0.3) == pytest.approx((2 ** 0.5 * 5.3, 2 ** 0.5 * 2.3))


@pytest.mark.parametrize("lanes, bounds", [(4, (-1.0, 13.0)), (2, (-1.0, 5.0))])
def test_observation_from_a_hand_built_road(lanes, bounds):
    from highway_env.vehicle.kinematics import Vehicle

    env, sim = _empty_road(lanes)
    base = env.unwrapped
    road, ego = base.road, base.vehicle
    ego.position = np.array([100.0, 4.0])
    ego.heading, ego.speed = 0.0, 9.0
    placed = [((130.0, 4.0), 11.0, 0.0), ((90.0, 0.0), 10.0, 0.05), ((112.0, 4.0), 12.0, 0.0)]
    for (x, y), speed, heading in placed:
        road.vehicles.append(Vehicle(road, np.array([x, y]), heading, speed))
    obs = observe(base, sim, ego_acceleration=(0.5, -0.25))
    scene = obs.scene
    np.testing.assert_allclose(scene.ego, [9.0, 0.0, 0.5, -0.25])
    np.testing.assert_allclose(scene.lanes, np.array(bounds) - 4.0)
    np.testing.assert_allclose(scene.mask, [1, 1, 1] + [0] * 7)
    # nearest first: (112, 4) is 12 m away, (90, 0) 10.8 m, (130, 4) 30 m
    expected = [[-10.0, -4.0, 10.0 * np.cos(0.05), 10.0 * np.sin(0.05)],
                [12.0, 0.0, 12.0, 0.0], [30.0, 0.0, 11.0, 0.0]]
    np.testing.assert_allclose(scene.obstacles[:3], expected, atol=1e-12)
    np.testing.assert_array_equal(scene.obstacles[3:], 0.0)  # empty slots are zeros, not copies
    from diffproj.learn.observation import to_observation

    vec, mask = to_observation(scene)
    assert vec.shape == (55,) and np.all(vec.reshape(11, 5)[4:] == 0) and mask.sum() == 3
    env.close()


def test_observation_keeps_only_the_ten_nearest():
    from highway_env.vehicle.kinematics import Vehicle

    env, sim = _empty_road(4)
    base = env.unwrapped
    ego = base.vehicle
    ego.position = np.array([0.0, 8.0])
    for i in range(14):
        base.road.vehicles.append(Vehicle(base.road, np.array([10.0 + 10.0 * i, 8.0]), 0.0, 10.0))
    scene = observe(base, sim).scene
    assert scene.mask.sum() == 10
    np.testing.assert_allclose(scene.obstacles[:, 0], 10.0 + 10.0 * np.arange(10))
    env.close()


@pytest.mark.parametrize("frequencies, tolerance", [((10, 5), 0.5), ((100, 25), 0.1)])
@pytest.mark.parametrize("name, speed, offset", [("straight", 10.0, 0.0), ("accelerate", 15.0, 0.0),
                                                 ("lane change", 10.0, 4.0), ("brake and change", 5.0, -4.0)])
def test_open_loop_execution_follows_the_plan(frequencies, tolerance, name, speed, offset):
    """Within 5 s, positions stay within 0.5 m (5 Hz policy, 10 Hz physics) or 0.1 m (25 / 100 Hz)
    of the plan; the error is highway-env's explicit Euler step, which shrinks with the step."""
    sim_hz, policy_hz = frequencies
    env, _ = _empty_road(4, ego_initial_speed=10.0, simulation_frequency=sim_hz, policy_frequency=policy_hz)
    ego = env.unwrapped.vehicle
    start = np.array(ego.position, dtype=float)
    xi = np.asarray(BehaviouralQP().solve(constant_behaviour([speed], [offset])[0],
                                          np.array([ego.speed, 0.0, 0.0, 0.0])), dtype=float)
    steps = 5 * policy_hz
    commands = open_loop_commands(xi, steps, 1.0 / policy_hz, speed=ego.speed, heading=ego.heading,
                                  length=ego.LENGTH, a_max=8.0, steer_max=0.6)
    assert not any(c.clipped for c in commands)
    errors = []
    for k, command in enumerate(commands):
        assert np.all(np.abs(command.action) <= 1.0)  # highway-env never clips it
        env.step(command.action.astype(np.float32))
        planned, _, _ = plan_state(xi, (k + 1) / policy_hz)
        errors.append(float(np.hypot(*(np.asarray(ego.position) - start - planned))))
    assert max(errors) < tolerance
    if offset:
        assert abs(ego.position[1] - start[1]) > 3.0  # most of the 4 m lane change happened
    env.close()


def _settings(**changes):
    return BenchSettings(preset=TINY, **changes)


@pytest.mark.parametrize("planner", PLANNER_NAMES)
@pytest.mark.parametrize("lanes", [2, 4])
def test_short_episode_for_every_planner(planner, lanes):
    job = Job(planner, lanes, 2.0, 5)
    record = run_job(job, _settings())
    assert record["planner"] == planner and record["lanes"] == lanes and record["seed"] == 5
    assert 1 <= record["steps"] <= 3 and len(record["speed"]) == record["steps"]
    assert len(record["timing"]["plan_ms"]) == record["steps"]
    assert record["plan_failures"] == 0
    assert all(np.isfinite(record["speed"])) and record["mean_speed"] > 0
    assert len(record["sample_kind"]) == record["steps"]
    kinds = {"sampler", "warm", "safety-follow", "safety-slower", "safety-stop"}
    if planner in ("cem", "mppi", "idm"):
        assert set(record["sample_kind"]) == {None}
    else:
        assert set(record["sample_kind"]) <= kinds
    json.dumps(record, allow_nan=False)


def test_unknown_planner_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown planner 'magic'"):
        make_planner("magic", PlannerConfig(), 8)
    with pytest.raises(ValueError, match="unknown preset"):
        get_preset("huge")


def test_same_seed_gives_identical_records():
    for planner in ("grid", "mppi"):
        a = run_job(Job(planner, 4, 2.5, 11), _settings())
        b = run_job(Job(planner, 4, 2.5, 11), _settings())
        assert without_timing([a]) == without_timing([b])
    c = run_job(Job("mppi", 4, 2.5, 12), _settings())
    assert without_timing([c])[0]["speed"] != without_timing([a])[0]["speed"]


def test_bench_resumes_after_interruption(tmp_path):
    settings = _settings()
    jobs = jobs_for(["grid", "mppi"], [4], [1.5], 2, 0)
    calls = []

    def flaky(job, s):
        if len(calls) == 2:
            raise KeyboardInterrupt  # the run dies while the third episode is in flight
        calls.append(job)
        return run_job(job, s)

    with pytest.raises(KeyboardInterrupt):
        run_bench(jobs, settings, tmp_path, progress=False, executor=flaky)
    assert len(read_records(tmp_path / "episodes.jsonl")) == 2
    # a torn write of the episode in flight must not break the resume
    with open(tmp_path / "episodes.jsonl", "ab") as fh:
        fh.write(b'{"planner": "mppi", "lanes"')
    calls.clear()
    records = run_bench(jobs, settings, tmp_path, progress=False, executor=lambda j, s: calls.append(j) or run_job(j, s))
    assert [j.key for j in calls] == [j.key for j in jobs[2:]]
    assert sorted(r["seed"] for r in records) == [0, 0, 1, 1]
    assert len(read_records(tmp_path / "episodes.jsonl")) == 4
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert {row["planner"] for row in summary} == {"grid", "mppi"} and all(r["episodes"] == 2 for r in summary)
    # other settings in the same directory are refused
    with pytest.raises(ValueError, match="other settings"):
        run_bench(jobs, _settings(batch=32), tmp_path, progress=False)


def test_torn_line_in_the_middle_is_an_error(tmp_path):
    from diffproj.bench.records import RecordFileError

    path = tmp_path / "episodes.jsonl"
    append_record(path, {"a": 1})
    with open(path, "ab") as fh:
        fh.write(b"{not json\n")
    append_record(path, {"a": 2})
    with pytest.raises(RecordFileError, match="line 2"):
        read_records(path)


def test_summary_leaves_crashed_episodes_out_of_the_speed():
    base = {"planner": "grid", "lanes": 4, "density": 2.5, "off_road": False, "timing": {"plan_ms": [1.0, 3.0]}}
    rows = summarise([base | {"seed": 0, "collided": True, "mean_speed": 2.0},
                      base | {"seed": 1, "collided": False, "mean_speed": 10.0},
                      base | {"seed": 2, "collided": False, "mean_speed": 12.0, "off_road": True}])
    (row,) = rows
    assert row["collision_rate"] == pytest.approx(1 / 3) and row["off_road_rate"] == pytest.approx(1 / 3)
    assert row["mean_speed"] == pytest.approx(11.0) and row["speed_std"] == pytest.approx(1.0)
    assert row["plan_ms_median"] == pytest.approx(2.0) and row["seeds"] == "0-2"


def test_presets_are_documented_configs():
    assert set(PRESETS) == {"cpu", "paper"}
    paper = PRESETS["paper"].sim
    assert (paper.duration, paper.simulation_frequency, paper.policy_frequency) == (50.0, 100, 25)
    assert PRESETS["paper"].batch == 1000 and PRESETS["paper"].episodes == 50
    assert all(SimConfig.units()[k] for k in ("duration", "simulation_frequency", "speed_limit"))
    with pytest.raises(ValueError, match="unknown config key"):
        SimConfig.from_dict({"lane_count": 4})
    with pytest.raises(ValueError, match="multiple of policy_frequency"):
        SimConfig(simulation_frequency=10, policy_frequency=3)


def test_the_paper_presets_penalties_reach_every_planner_and_its_settings_id():
    """The paper preset's ``projection_changes`` (collision and acceleration penalties 500) are
    in the projection of every planner it builds and in its settings id; the cpu preset has none,
    so its dict (and the stored runs' settings ids) carry no such key; bad pairs name the field."""
    from diffproj.sim.config import Preset
    from diffproj.sim.settings import BenchSettings, planner_config

    paper = planner_config(BenchSettings(preset=PRESETS["paper"]), 4, 1.5, history=False).projection.admm
    cpu = planner_config(BenchSettings(preset=PRESETS["cpu"]), 4, 1.5, history=False).projection.admm
    assert (paper.rho_obstacle, paper.rho_acceleration, paper.iterations) == (500.0, 500.0, 100)
    assert (cpu.rho_obstacle, cpu.rho_acceleration, cpu.iterations) == (100.0, 100.0, 50)
    assert paper.replace(rho_obstacle=100.0, rho_acceleration=100.0, iterations=50) == cpu
    assert "projection_changes" not in PRESETS["cpu"].to_dict()
    assert PRESETS["paper"].to_dict()["projection_changes"] == [["rho_obstacle", 500.0], ["rho_acceleration", 500.0]]
    plain = BenchSettings(preset=PRESETS["paper"].replace(projection_changes=()))
    assert plain.fingerprint() != BenchSettings(preset=PRESETS["paper"]).fingerprint()
    for bad, match in (((("iterations", 3),), "neither iterations"), ((("rho_obstacle", 1.0), ("rho_obstacle", 2.0)),
                                                                     "each field once"),
                       ((("bogus", 1.0),), "unknown field"), ((("rho_lane", -1.0),), "rho_lane"), ((("x",),), "pairs")):
        with pytest.raises(ValueError, match=f"Preset.projection_changes: .*{match}"):
            Preset(projection_changes=bad)


def test_bench_cli_smoke(tmp_path, capsys):
    from diffproj.cli import main

    out = tmp_path / "bench"
    rc = main(["bench", "--planner", "grid", "--density", "1.5", "--episodes", "1", "--duration", "0.4",
               "--batch", "16", "--iterations", "3", "--out", str(out), "--quiet"])
    assert rc == 0
    assert "grid" in capsys.readouterr().out
    assert (out / "episodes.jsonl").exists() and (out / "summary.csv").exists()
    rc = main(["bench", "--planner", "grid", "--density", "1.5", "--episodes", "1", "--duration", "0.4",
               "--batch", "16", "--iterations", "3", "--out", str(out), "--quiet"])
    assert rc == 0 and len(read_records(out / "episodes.jsonl")) == 1  # resumed: nothing re-run


def test_batch_goal_grids_split_speeds_and_positions():
    """The published goal grid keeps 25 : 40 (25 x 40 at 1000, 12 x 20 at 250); the road sampler
    has 1.3 speeds per position (18 x 13 at 250: 1.8 m/s between terminal speeds from 0 to 30
    m/s), and the planner draws its anchors from that grid."""
    from diffproj.planners.batch_mpc import BatchMPCPlanner, goal_grid, goal_split

    assert goal_split(1000) == (25, 40) and goal_split(250) == (12, 20)
    assert goal_split(250, 1.3) == (18, 13)
    speeds, positions = goal_grid(20.0, -2.0, 6.0, 250, sampler="road", speeds_per_position=1.3)
    assert speeds.shape == positions.shape == (234,)
    np.testing.assert_allclose(np.unique(speeds), np.linspace(0.0, 30.0, 18))
    config = PlannerConfig()
    assert make_planner("batch", config, 250).describe()["goal_grid"] == [18, 13]
    assert make_planner("batch", config, 250, sampler="published").describe()["goal_grid"] == [12, 20]
    assert isinstance(make_planner("batch", config, 250), BatchMPCPlanner)
