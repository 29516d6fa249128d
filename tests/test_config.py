import dataclasses
import json
from pathlib import Path

import pytest

from diffproj.config import (AdmmConfig, BasisConfig, ExecutionConfig, PlannerConfig, ProblemConfig,
                             ProjectionConfig, SelectionConfig)

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.parametrize("cls, field, value", [
    (ProblemConfig, "v_max", -1.0),
    (ProblemConfig, "ellipse_a", float("nan")),
    (ProblemConfig, "v_min", 40.0),
    (ProblemConfig, "max_obstacles", 65),
    (AdmmConfig, "rho_obstacle", 0.0),
    (AdmmConfig, "iterations", -3),
    (AdmmConfig, "rho_growth", (1.0, -2.0)),
    (ExecutionConfig, "history", 1),
    (ExecutionConfig, "chunk_size", -1),
    (ExecutionConfig, "shard_batch", "yes"),
    (BasisConfig, "horizon", 0.0),
    (BasisConfig, "degree", 2),
    (SelectionConfig, "top_k", 0),
])
def test_bad_values_name_the_field(cls, field, value):
    with pytest.raises(ValueError, match=f"^{cls.__name__}.{field}: ") as info:
        cls(**{field: value})
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("field, value, part", [("v_max", -1.0, "ProblemConfig"), ("iterations", 1.5, "AdmmConfig"),
                                                ("checkpoint", "no", "ExecutionConfig")])
def test_updated_validates_in_the_owning_part(field, value, part):
    with pytest.raises(ValueError, match=f"^{part}.{field}: "):
        ProjectionConfig().updated(**{field: value})


def test_the_parts_split_the_fields_by_concept():
    names = {kind: [f.name for f in dataclasses.fields(kind)] for kind in (ProblemConfig, AdmmConfig, ExecutionConfig)}
    assert names[ProblemConfig] == ["max_obstacles", "ellipse_a", "ellipse_b", "v_min", "v_max", "a_max"]
    assert set(names[AdmmConfig]) == {"rho_anchor", "rho_obstacle", "rho_velocity", "rho_acceleration", "rho_lane",
                                      "rho_growth", "iterations"}
    assert names[ExecutionConfig] == ["history", "checkpoint", "chunk_size", "shard_batch"]
    with pytest.raises(ValueError, match="ProjectionConfig.admm: must be a AdmmConfig, got ProblemConfig"):
        ProjectionConfig(admm=ProblemConfig())


def test_updated_routes_each_field_to_its_part_and_rejects_unknown_names():
    base = ProjectionConfig()
    cfg = base.updated(iterations=50, history=False, v_max=25.0, rho_lane=3.0)
    assert cfg.admm == AdmmConfig(iterations=50, rho_lane=3.0)
    assert cfg.problem == ProblemConfig(v_max=25.0) and cfg.execution == ExecutionConfig(history=False)
    assert base == ProjectionConfig() and base.updated() == base
    with pytest.raises(ValueError, match=r"unknown field\(s\) \['itrations'\]; known fields are \[.*'iterations'"):
        base.updated(itrations=5)
    assert base.replace(admm=AdmmConfig(iterations=3)).admm.iterations == 3
    with pytest.raises(ValueError, match=r"ProjectionConfig.replace: .*field\(s\) \['iterations'\]; use ProjectionConfig.updated"):
        base.replace(iterations=3)


def test_scaled_multiplies_the_four_constraint_penalties():
    cfg = ProjectionConfig().scaled(2.0)
    assert cfg.admm == AdmmConfig().scaled(2.0) == AdmmConfig(rho_obstacle=200.0, rho_velocity=200.0,
                                                             rho_acceleration=200.0, rho_lane=200.0)
    assert cfg.problem == ProblemConfig() and cfg.execution == ExecutionConfig()
    with pytest.raises(ValueError, match="AdmmConfig.factor"):
        ProjectionConfig().scaled(0.0)


def test_from_dict_reads_the_flat_and_the_nested_form_and_rejects_a_mix():
    flat = {"iterations": 50, "v_max": 30, "history": False, "rho_growth": [0.1, 10.0]}
    nested = {"problem": {"v_max": 30}, "admm": {"iterations": 50, "rho_growth": [0.1, 10.0]},
              "execution": {"history": False}}
    cfg = ProjectionConfig.from_dict(flat)
    assert cfg == ProjectionConfig.from_dict(nested) == ProjectionConfig().updated(
        iterations=50, history=False, rho_growth=(0.1, 10.0))
    assert ProjectionConfig.from_dict({}) == ProjectionConfig()
    with pytest.raises(ValueError, match=r"mixes the nested form \['admm'\] with flat field\(s\) \['v_max'\]"):
        ProjectionConfig.from_dict({"admm": {"iterations": 5}, "v_max": 20.0})
    with pytest.raises(ValueError, match=r"ProblemConfig: unknown config key\(s\) \['iterations'\]"):
        ProjectionConfig.from_dict({"problem": {"iterations": 5}})
    with pytest.raises(ValueError, match="ProjectionConfig.execution: must be a mapping"):
        ProjectionConfig.from_dict({"execution": True})


def test_unknown_keys_are_rejected():
    with pytest.raises(ValueError, match="rho_obstcle"):
        ProjectionConfig.from_dict({"rho_obstcle": 10.0})
    with pytest.raises(ValueError, match="projektion"):
        PlannerConfig.from_dict({"projektion": {}})


def test_round_trip_and_units():
    cfg = PlannerConfig.from_dict({"projection": {"iterations": 7}, "basis": {"horizon": 10.0}})
    assert cfg.projection.admm.iterations == 7 and cfg.basis.horizon == 10.0
    assert ProjectionConfig.units()["v_max"] == "m/s" and ProjectionConfig.units()["iterations"] == "-"
    assert set(ProjectionConfig.units()) == {f.name for kind in (ProblemConfig, AdmmConfig, ExecutionConfig)
                                             for f in dataclasses.fields(kind)}
    assert all(u for u in ProjectionConfig.units().values())
    assert hash(cfg) == hash(PlannerConfig.from_dict(cfg.to_dict()))
    stored = json.loads(json.dumps(cfg.to_dict()))  # as written to JSON files: tuples become lists
    assert set(stored["projection"]) == {"problem", "admm", "execution"}
    assert PlannerConfig.from_dict(stored) == cfg
    assert ProjectionConfig.from_dict(stored["projection"]) == cfg.projection


def test_flat_planner_config_of_a_training_checkpoint_still_resumes():
    """A checkpoint's run id stores the planner config; one stored in the flat projection form
    is the same run as its nested form (``same_run``), another config is not."""
    from diffproj.learn.train import same_run

    cfg = PlannerConfig(projection=ProjectionConfig().updated(iterations=50, history=False))
    run_id = {"train": {"steps": 10}, "planner": json.loads(json.dumps(cfg.to_dict())), "dataset": ["abc"]}
    flat = dict(run_id["planner"], projection={k: v for part in run_id["planner"]["projection"].values()
                                                for k, v in part.items()})
    assert same_run(run_id, run_id) and same_run(dict(run_id, planner=flat), run_id)
    assert not same_run(dict(run_id, planner=dict(flat, projection=dict(flat["projection"], iterations=51))), run_id)
    assert not same_run(dict(run_id, planner={"projection": {"bogus": 1}}), run_id)
    assert not same_run(None, run_id)


def test_stored_driving_runs_load_and_resume(tmp_path):
    """Every stored docs/driving run's settings rebuild to its settings id, and a resume of
    the run (its run.json and its records, copied) is accepted and rewrites nothing."""
    from diffproj.bench.records import read_records
    from diffproj.bench.runner import check_run_file
    from diffproj.sim.config import get_preset
    from diffproj.sim.settings import BenchSettings, planner_config

    runs = sorted((ROOT / "docs" / "driving").rglob("run.json"))
    assert len(runs) >= 4
    for i, run_file in enumerate(runs):
        stored = json.loads(run_file.read_text())
        settings = BenchSettings(preset=get_preset(stored["preset"]["name"]), traffic=stored["traffic"],
                                 batch=stored["batch"], iterations=stored["iterations"],
                                 duration=stored["duration"], dtype=stored["dtype"], step=stored["step"],
                                 sim_changes=tuple(tuple(kv) for kv in stored["sim_changes"]))
        assert settings.fingerprint() == stored["settings_id"], run_file
        out = tmp_path / str(i)
        out.mkdir()
        (out / "run.json").write_text(run_file.read_text())
        records = read_records(run_file.parent / "episodes.jsonl")
        assert records and check_run_file(out, settings, (), records) == tuple(stored["seeds"]), run_file
        assert (out / "run.json").read_text() == run_file.read_text()
        pconf = planner_config(settings, 4, 1.0, history=False)
        assert pconf.projection.admm.iterations == stored["iterations"]
        assert not pconf.projection.execution.history


def test_stored_flat_projection_config_loads():
    """docs/figures/convergence_numbers.json stores the default config in the flat form."""
    stored = json.loads((ROOT / "docs" / "figures" / "convergence_numbers.json").read_text())["config"]
    assert "iterations" in stored and ProjectionConfig.from_dict(stored) == ProjectionConfig()


def test_shipped_weights_metadata_loads():
    from diffproj.learn.train import TrainConfig
    from diffproj.learn.weights import WEIGHTS_DIR, load_weights

    metas = sorted(WEIGHTS_DIR.glob("*.json"))
    assert len(metas) == 4
    for meta_path in metas:
        model, meta = load_weights(meta_path)
        assert model.config.v_max == 30.0
        assert TrainConfig.from_dict(meta["train"]).kind == meta["kind"]


def test_execution_only_changes_keep_the_cached_matrices():
    from diffproj.projection import ProjectionSolver, problem

    base = ProjectionSolver(ProjectionConfig().updated(iterations=17, rho_lane=91.0))
    mats = base.matrices
    before = problem._matrices.cache_info()
    for change in ({"history": False}, {"checkpoint": True}, {"chunk_size": 8}, {"shard_batch": False}):
        other = ProjectionSolver(base.config.updated(**change))
        assert other.matrices is mats
    after = problem._matrices.cache_info()
    assert after.misses == before.misses and after.hits == before.hits + 4
    assert ProjectionSolver(base.config.updated(rho_lane=92.0)).matrices is not mats
