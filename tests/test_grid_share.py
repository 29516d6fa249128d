"""The learned planners' mixed sampler (``grid_share``): the batch's first rows are the road-wide
grid of the grid planner, the rest the network's samples; checked at every boundary."""

from __future__ import annotations

import json

import jax.numpy as jnp
import numpy as np
import pytest

from diffproj.behaviour import clip_behaviour, road_grid, road_grid_size
from diffproj.learn.weights import load_planner_model
from diffproj.planners import make_planner
from diffproj.planners.base import StepContext
from diffproj.safety import safety_rows
from diffproj.scene_json import builtin_scenes
from diffproj.sim.config import get_preset
from diffproj.sim.settings import BenchSettings, planner_config

CONTEXT = StepContext(step=0, dt=0.2, displacement=np.zeros(2))


def _config():
    return planner_config(BenchSettings(preset=get_preset("cpu")), 4, 1.5)


def _scene():
    return {s.name: s.scene for s in builtin_scenes()}["four-lane-dense"]


@pytest.mark.parametrize("batch", [1, 4, 25, 100, 250, 1000])
def test_road_grid_size_counts_the_rows_road_grid_gives(batch):
    assert road_grid(_scene(), batch, 30.0).shape[0] == road_grid_size(batch)


@pytest.mark.parametrize("name", ["supervised", "self-supervised"])
def test_mixed_batch_starts_with_the_grid_and_keeps_the_network_rows(name):
    """Rows 0..G-1 are the QP anchors of the clipped road grid (zero multipliers); the other
    B - G rows are the network's draws for a batch of B - G. Batch 40, share 0.25: 10 grid rows
    asked, road_grid keeps 2 speeds x 5 offsets = 10."""
    config, scene, model = _config(), _scene(), load_planner_model(name)
    mixed = make_planner(name, config, 40, model=model, grid_share=0.25)
    alone = make_planner(name, config, 30, model=model)
    mixed.reset(3)
    alone.reset(3)
    g = mixed.grid_inputs_count()
    assert g == 10 and mixed.describe()["grid_rows"] == 10 and mixed.describe()["grid_share"] == 0.25
    p = mixed.grid_inputs(scene)
    v_max, m = config.projection.problem.v_max, config.behaviour.num_segments
    np.testing.assert_array_equal(p, clip_behaviour(road_grid(scene, 10, v_max), scene.lanes, v_max, m))
    got, ref = mixed.anchors(scene, CONTEXT), alone.anchors(scene, CONTEXT)
    grid_anchors = np.asarray(mixed.planner.behaviour_anchors(mixed.device_scene(scene), jnp.asarray(p, jnp.float32)))
    np.testing.assert_allclose(got.xi_star[:g], grid_anchors, rtol=0, atol=0)
    np.testing.assert_array_equal(got.lam0[:g], 0.0)
    np.testing.assert_array_equal(got.xi_star[g:], ref.xi_star)
    np.testing.assert_array_equal(got.lam0[g:], ref.lam0)
    assert np.any(got.lam0[g:] != 0)  # the network's multipliers are not all zero, so the check bites
    out = mixed.plan(scene, CONTEXT)
    assert np.all(np.isfinite(out.xi)) and np.isfinite(out.residual)


def test_share_zero_is_the_network_alone():
    config, scene, model = _config(), _scene(), load_planner_model("supervised")
    a, b = make_planner("supervised", config, 16, model=model), make_planner("supervised", config, 16, model=model,
                                                                            grid_share=0.0)
    a.reset(1)
    b.reset(1)
    assert b.grid_inputs(scene) is None and "grid_rows" not in b.describe()
    np.testing.assert_array_equal(a.anchors(scene, CONTEXT).xi_star, b.anchors(scene, CONTEXT).xi_star)


@pytest.mark.parametrize("share", [-0.1, 1.0, 2.0, float("nan"), "x"])
def test_bad_shares_are_refused(share):
    with pytest.raises(ValueError, match="grid_share"):
        make_planner("supervised", _config(), 16, model=load_planner_model("supervised"), grid_share=share)
    with pytest.raises(ValueError, match="BenchSettings.grid_share"):
        BenchSettings(preset=get_preset("cpu"), grid_share=share)


def test_a_share_that_leaves_no_network_row_and_other_planners_are_refused():
    with pytest.raises(ValueError, match="leaves no network sample"):
        make_planner("supervised", _config(), 4, model=load_planner_model("supervised"), grid_share=0.9)
    with pytest.raises(ValueError, match="learned planners"):
        make_planner("grid", _config(), 16, grid_share=0.1)


def test_the_share_is_part_of_the_settings_only_when_set():
    base = BenchSettings(preset=get_preset("cpu"))
    assert "grid_share" not in base.to_dict()
    assert BenchSettings(preset=get_preset("cpu"), grid_share=0.0).fingerprint() == base.fingerprint()
    mixed = BenchSettings(preset=get_preset("cpu"), grid_share=0.1)
    assert mixed.to_dict()["grid_share"] == 0.1 and mixed.fingerprint() != base.fingerprint()


@pytest.mark.parametrize("argv, message", [
    (["--planner", "grid", "--grid-share", "0.1"], "--grid-share applies to the learned planners"),
    (["--planner", "supervised", "--grid-share", "1.5"], "grid_share must be in [0, 1)"),
    (["--planner", "supervised", "--grid-share", "0.9", "--batch", "4"], "leaves no network sample"),
])
def test_bench_refuses_bad_grid_shares_in_one_line(argv, message, bench_refusal):
    bench_refusal(argv, message)


def test_a_mixed_run_cannot_resume_into_an_unmixed_directory(tmp_path):
    from diffproj.bench.runner import RunDirectoryError, check_run_file

    out = tmp_path / "run"
    out.mkdir()
    check_run_file(out, BenchSettings(preset=get_preset("cpu")), seeds=[0])
    with pytest.raises(RunDirectoryError):
        check_run_file(out, BenchSettings(preset=get_preset("cpu"), grid_share=0.1), seeds=[0])
    assert "grid_share" not in json.loads((out / "run.json").read_text())


def test_sample_kind_names_the_grid_rows_and_leaves_the_fixed_rows_theirs():
    """Batch 40, share 0.25: rows 0-9 are the grid's, the safety candidates' rows (``safety_rows``)
    and the last row keep the kinds the unmixed planner gives them, the rest are the network's."""
    config, scene, model = _config(), _scene(), load_planner_model("supervised")
    mixed = make_planner("supervised", config, 40, model=model, grid_share=0.25)
    alone = make_planner("supervised", config, 40, model=model)
    for p in (mixed, alone):
        p.reset(0)
        p.plan(scene, CONTEXT)  # leaves a previous plan (the last row is the warm start where used)
    kinds = [mixed.sample_kind(i, 40) for i in range(40)]
    fixed = safety_rows(40)
    assert config.safety.candidates and len(fixed) > 0
    assert kinds[:10] == ["grid"] * 10 and kinds[10:fixed.start] == ["sampler"] * (fixed.start - 10)
    assert kinds[fixed.start:] == [alone.sample_kind(i, 40) for i in range(fixed.start, 40)]
    assert "sampler" not in kinds[fixed.start:39] and "grid" not in kinds[10:]
    assert "grid" not in [alone.sample_kind(i, 40) for i in range(40)]
