"""The learned planners' shared shifts (``shift_std``): one speed shift and one lateral shift per
sample, added to all its speed inputs and all its offsets; checked at every boundary."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffproj.learn.weights import load_planner_model
from diffproj.planners import make_planner
from diffproj.planners.base import StepContext
from diffproj.planners.learned import _sample_cvae, _sample_mlp
from diffproj.scene_json import builtin_scenes
from diffproj.sim.config import get_preset
from diffproj.sim.settings import BenchSettings, planner_config

CONTEXT = StepContext(step=0, dt=0.2, displacement=np.zeros(2))


def _config():
    return planner_config(BenchSettings(preset=get_preset("cpu")), 4, 1.5)


def _scene():
    return {s.name: s.scene for s in builtin_scenes()}["four-lane-dense"]


def _obs(model, scene):
    obs, _ = model.observe(scene, _config().projection.problem.max_obstacles)
    return jnp.asarray(obs, jnp.float32)


def test_shifts_add_one_speed_and_one_lateral_value_per_sample():
    """With shifts (s_v, s_y), each sample's difference to the zero-shift draw of the same key is
    one value on all its speed inputs and one on all its offsets; row 0 stays the network's mean;
    the values' spread is s_v and s_y: over B - 1 = 3999 draws the sample standard deviation of a
    normal has a standard error of s / sqrt(2 (B - 2)) = 1.1 % of s, so 5 % is over 4 errors."""
    model = load_planner_model("self-supervised")
    obs, key, batch = _obs(model, _scene()), jax.random.PRNGKey(7), 4000
    m = _config().behaviour.num_segments
    sigma = np.concatenate([np.full(m, 2.0), np.full(m, 1.0)])
    plain, lam0 = _sample_mlp(model.network, obs, key, batch, (sigma, (0.0, 0.0)), jnp.float32)
    shifted, lam1 = _sample_mlp(model.network, obs, key, batch, (sigma, (5.0, 4.0)), jnp.float32)
    mean, _ = model.network(obs)
    np.testing.assert_array_equal(shifted[0], np.asarray(mean, np.float32))
    np.testing.assert_array_equal(plain[0], shifted[0])
    np.testing.assert_array_equal(lam0, lam1)
    d = np.asarray(shifted, np.float64)[1:] - np.asarray(plain, np.float64)[1:]
    speed, offset = d[:, :m], d[:, m:]
    # float32: p + sigma eps + s delta against p + sigma eps, |p| + |s delta| up to about 60, so a
    # rounding of 4e-6 per input; the spread across a sample's inputs stays below 1e-5
    assert np.max(np.ptp(speed, axis=1)) < 1e-5 and np.max(np.ptp(offset, axis=1)) < 1e-5
    assert abs(np.std(speed[:, 0]) / 5.0 - 1.0) < 0.05 and abs(np.std(offset[:, 0]) / 4.0 - 1.0) < 0.05
    assert abs(np.corrcoef(speed[:, 0], offset[:, 0])[0, 1]) < 0.1  # two independent draws


@pytest.mark.parametrize("name", ["supervised", "self-supervised"])
def test_zero_shifts_are_the_sampler_without_them(name):
    """A planner made with shift_std (0, 0) gives the anchors of one made without it, bitwise, and
    describes itself as before (so records driven before the option existed keep their settings)."""
    config, scene, model = _config(), _scene(), load_planner_model(name)
    a = make_planner(name, config, 16, model=model)
    b = make_planner(name, config, 16, model=model, shift_std=(0.0, 0.0))
    c = make_planner(name, config, 16, model=model, shift_std=(5.0, 4.0))
    for p in (a, b, c):
        p.reset(1)
    assert "shift_std" not in a.describe() and a.describe() == b.describe()
    assert c.describe()["shift_std"] == {"speed_mps": 5.0, "offset_m": 4.0}
    np.testing.assert_array_equal(a.anchors(scene, CONTEXT).xi_star, b.anchors(scene, CONTEXT).xi_star)
    assert not np.array_equal(a.anchors(scene, CONTEXT).xi_star, c.anchors(scene, CONTEXT).xi_star)
    out = c.plan(scene, CONTEXT)
    assert np.all(np.isfinite(out.xi)) and np.isfinite(out.residual)


@pytest.mark.parametrize("shift", [(-1.0, 0.0), (1.0,), (1.0, float("nan")), "x", (1.0, 2.0, 3.0)])
def test_bad_shifts_are_refused(shift):
    with pytest.raises(ValueError, match="shift_std"):
        make_planner("self-supervised", _config(), 16, model=load_planner_model("self-supervised"), shift_std=shift)
    with pytest.raises(ValueError, match="BenchSettings.shift_std"):
        BenchSettings(preset=get_preset("cpu"), shift_std=shift)


def test_cvae_shifts_keep_the_latent_draws():
    """The CVAE's rows with shifts are its rows without them (the same latent draws, decoded) plus
    one value on all speed inputs and one on all offsets of each row, with the multipliers
    unchanged; the spread of those values is s_v and s_y (over 4000 rows a standard error of
    1.1 %, so 5 % is over 4 errors)."""
    model = load_planner_model("supervised")
    obs, key, batch = _obs(model, _scene()), jax.random.PRNGKey(3), 4000
    m = _config().behaviour.num_segments
    zeros = np.zeros(2 * m)
    plain, lam0 = _sample_cvae(model.network, obs, key, batch, (zeros, (0.0, 0.0)), jnp.float32)
    shifted, lam1 = _sample_cvae(model.network, obs, key, batch, (zeros, (5.0, 4.0)), jnp.float32)
    np.testing.assert_array_equal(lam0, lam1)
    d = np.asarray(shifted, np.float64) - np.asarray(plain, np.float64)
    speed, offset = d[:, :m], d[:, m:]
    # float32 rounding of p + s delta with |p| + |s delta| up to about 60: below 1e-5 across a row
    assert np.max(np.ptp(speed, axis=1)) < 1e-5 and np.max(np.ptp(offset, axis=1)) < 1e-5
    assert abs(np.std(speed[:, 0]) / 5.0 - 1.0) < 0.05 and abs(np.std(offset[:, 0]) / 4.0 - 1.0) < 0.05


@pytest.mark.parametrize("name", ["grid", "mppi"])
def test_other_planners_refuse_shifts(name):
    with pytest.raises(ValueError, match="learned planners"):
        make_planner(name, _config(), 16, shift_std=(1.0, 0.0))


def test_the_shifts_are_part_of_the_settings_only_when_set(tmp_path):
    from diffproj.bench.runner import RunDirectoryError, check_run_file

    base = BenchSettings(preset=get_preset("cpu"))
    assert "shift_std" not in base.to_dict()
    assert BenchSettings(preset=get_preset("cpu"), shift_std=(0, 0)).fingerprint() == base.fingerprint()
    shifted = BenchSettings(preset=get_preset("cpu"), shift_std="5,4")
    assert shifted.to_dict()["shift_std"] == [5.0, 4.0] and shifted.fingerprint() != base.fingerprint()
    out = tmp_path / "run"
    out.mkdir()
    check_run_file(out, base, seeds=[0])
    with pytest.raises(RunDirectoryError):
        check_run_file(out, shifted, seeds=[0])


@pytest.mark.parametrize("argv, message", [
    (["--planner", "grid", "--shift-std", "5,4"], "--shift-std applies to the learned planners"),
    (["--planner", "self-supervised", "--shift-std", "5"], "shift_std must be two finite numbers"),
    (["--planner", "self-supervised", "--shift-std", "5,-1"], "shift_std must be two finite numbers"),
])
def test_bench_refuses_bad_shifts_in_one_line(argv, message, bench_refusal):
    bench_refusal(argv, message)
