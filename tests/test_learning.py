"""Learning stack: network shapes/dtypes, a training step lowers the loss, gradients reach the
parameters through the projection, checkpoints round-trip and resume, shards are verified,
weights load (shipped ones included) and drive."""

from __future__ import annotations

import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffproj.bench.runner import Job, run_job
from diffproj.sim.settings import BenchSettings, planner_config
from diffproj.learn.collect import collect
from diffproj.learn.data import DatasetError, load_dataset, read_manifest
from diffproj.learn.models import CVAE, BehaviourMLP, ModelConfig
from diffproj.learn.train import TrainConfig, init_model, loss_fn, make_optimizer, split_rows, train
from diffproj.learn.weights import WeightsError, load_planner_model, load_weights, save_weights
from diffproj.planner import Planner
from diffproj.planners.cem import CEMConfig
from diffproj.sim.config import Preset, SimConfig, get_preset
from diffproj.tolerances import tolerances_for

TINY = Preset(name="test", sim=SimConfig(duration=0.6, simulation_frequency=10, policy_frequency=5),
              batch=16, iterations=5, mppi_iterations=3, episodes=2)
SMALL_MODEL = dict(model=ModelConfig(hidden=16, depth=1), batch_size=4, unroll=3, checkpoint_every=2, validation_fraction=0.25)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("expert")
    collect(out, BenchSettings(preset=TINY), lanes=[4], densities=[1.5], episodes=3, seed=0,
            cem=CEMConfig(rounds=2, elites=4), progress=False)
    return out


def _pconf():
    return planner_config(BenchSettings(preset=get_preset("cpu")), 4, 1.5)


def test_collect_writes_verified_resumable_shards(dataset):
    manifest = read_manifest(dataset)
    assert len(manifest["shards"]) == 3 and manifest["recipe"]["planner"] == "cem"
    data = load_dataset(dataset)
    n = data["observation"].shape[0]
    assert n == sum(s["rows"] for s in manifest["shards"]) and n >= 3
    assert data["expert"].shape == (n, 200) and data["multipliers"].shape == (n, 22)
    assert np.all(np.isfinite(data["expert"]))
    np.testing.assert_allclose(data["expert"][:, 0], 0.0, atol=1e-4)  # trajectories start at the ego
    entries = collect(dataset, BenchSettings(preset=TINY), lanes=[4], densities=[1.5], episodes=3, seed=0,
                      cem=CEMConfig(rounds=2, elites=4), progress=False)
    assert entries == []  # everything was there already


def test_truncated_shard_is_detected(dataset, tmp_path):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(dataset, copy)
    shard = copy / read_manifest(copy)["shards"][1]["file"]
    shard.write_bytes(shard.read_bytes()[:-20])
    with pytest.raises(DatasetError, match="truncated or corrupted"):
        load_dataset(copy)
    with pytest.raises(DatasetError, match="no shards"):
        load_dataset(tmp_path / "empty")


@pytest.mark.parametrize("kind", ["cvae", "mlp"])
def test_network_shapes_and_dtypes(kind):
    cfg = ModelConfig(hidden=8, depth=2)
    model = (CVAE if kind == "cvae" else BehaviourMLP)(cfg, key=jax.random.PRNGKey(0))
    obs = jnp.zeros((5, 55), jnp.float32)
    if kind == "cvae":
        mean, std = jax.vmap(model.encode)(obs, jnp.zeros((5, 200)))
        assert mean.shape == std.shape == (5, 2) and bool(jnp.all(std > 0))
        p, lam = jax.vmap(model.decode)(mean, obs)
    else:
        p, lam = jax.vmap(model)(obs)
    assert p.shape == (5, 8) and lam.shape == (5, 22)
    assert p.dtype == lam.dtype == jnp.float32
    assert bool(jnp.all((p[:, :4] >= 0) & (p[:, :4] <= cfg.v_max)))


def _batch(dataset, n=4):
    data = load_dataset(dataset)
    return {k: jnp.asarray(v[:n]) for k, v in data.items() if k not in ("seed", "step")}


# the CVAE through the projection (52 s on the 2-core VM) runs with -m slow; the MLP through the
# projection and both without it in the default run
@pytest.mark.parametrize("kind,projection", [pytest.param("cvae", True, marks=pytest.mark.slow), ("cvae", False),
                                             ("mlp", True), ("mlp", False)])
def test_one_step_lowers_the_loss_and_gradients_flow_through_the_projection(dataset, kind, projection):
    cfg = TrainConfig(kind=kind, projection=projection, learning_rate=3e-3, **SMALL_MODEL)
    planner = Planner(_pconf())
    model = init_model(cfg, planner.config)
    rows = _batch(dataset)
    key = jax.random.PRNGKey(0)
    value_and_grad = eqx.filter_jit(eqx.filter_value_and_grad(loss_fn, has_aux=True))
    (loss0, _), grads = value_and_grad(model, rows, key, 0.1, planner, cfg)
    leaves = [g for g in jax.tree_util.tree_leaves(eqx.filter(grads, eqx.is_array))]
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in leaves)
    assert sum(float(jnp.sum(jnp.abs(g))) for g in leaves) > 0
    opt = make_optimizer(cfg)
    state = opt.init(eqx.filter(model, eqx.is_array))
    updates, _ = opt.update(grads, state, eqx.filter(model, eqx.is_array))
    model1 = eqx.apply_updates(model, updates)
    (loss1, _), _ = value_and_grad(model1, rows, key, 0.1, planner, cfg)
    assert float(loss1) < float(loss0)


def test_projection_changes_the_gradient(dataset):
    """With the projection in the loss, the multiplier head gets a gradient; without it, none."""
    planner = Planner(_pconf())
    rows = _batch(dataset)
    grads = {}
    for projection in (True, False):
        cfg = TrainConfig(kind="mlp", projection=projection, **SMALL_MODEL)
        model = init_model(cfg, planner.config)
        g = eqx.filter_jit(eqx.filter_grad(lambda m: loss_fn(m, rows, jax.random.PRNGKey(0), 0.0, planner, cfg)[0]))(model)
        grads[projection] = np.asarray(g.net.head.weight)[8:]  # rows of the 22 multiplier outputs
    assert np.abs(grads[True]).sum() > 0 and np.abs(grads[False]).sum() == 0


def test_training_resumes_to_the_same_result(dataset, tmp_path):
    cfg = TrainConfig(kind="mlp", steps=4, **SMALL_MODEL)
    whole = train(dataset, tmp_path / "whole", cfg, _pconf(), progress=False)
    train(dataset, tmp_path / "split", cfg, _pconf(), progress=False, steps=2)  # "interrupted" at step 2
    meta = json.loads((tmp_path / "split" / "checkpoint.json").read_text())
    assert meta["step"] == 2
    resumed = train(dataset, tmp_path / "split", cfg, _pconf(), progress=False)
    a = jax.tree_util.tree_leaves(eqx.filter(whole["model"], eqx.is_array))
    b = jax.tree_util.tree_leaves(eqx.filter(resumed["model"], eqx.is_array))
    assert all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(a, b))
    assert [h["loss"] for h in whole["history"]] == [h["loss"] for h in resumed["history"]]
    assert (tmp_path / "whole" / "loss_curve.png").stat().st_size > 0
    with pytest.raises(ValueError, match="another run"):
        train(dataset, tmp_path / "split", cfg.replace(seed=1), _pconf(), progress=False)


def test_weights_round_trip_and_clear_errors(tmp_path):
    model = BehaviourMLP(ModelConfig(hidden=8, depth=1), key=jax.random.PRNGKey(3))
    path = save_weights(tmp_path / "m", "mlp", model, {"note": "test"})
    loaded, meta = load_weights(path, "mlp")
    assert meta["note"] == "test"
    obs = jnp.ones(55)
    np.testing.assert_array_equal(np.asarray(loaded(obs)[0]), np.asarray(model(obs)[0]))
    with pytest.raises(WeightsError, match="expected 'cvae'"):
        load_weights(path, "cvae")
    path.write_bytes(path.read_bytes()[:-8])
    with pytest.raises(WeightsError, match="corrupted or truncated"):
        load_weights(path)
    with pytest.raises(WeightsError, match="does not exist"):
        load_weights(tmp_path / "missing.eqx")


@pytest.mark.parametrize("name", ["supervised", "self-supervised"])
def test_shipped_weights_load_and_plan_finite_on_builtin_scenes(name):
    from diffproj.planners import make_planner
    from diffproj.planners.base import StepContext
    from diffproj.scene_json import builtin_scenes

    planner = make_planner(name, _pconf().replace(projection=_pconf().projection.updated(iterations=10)), 32,
                           model=load_planner_model(name))
    for spec in builtin_scenes():
        planner.reset(0)
        out = planner.plan(spec.scene, StepContext(step=0, dt=0.2, displacement=np.zeros(2)))
        assert out.xi.shape == (22,) and np.all(np.isfinite(out.xi)) and np.isfinite(out.residual)


def test_learned_planner_drives_a_short_episode():
    record = run_job(Job("self-supervised", 4, 2.0, 1), BenchSettings(preset=TINY))
    assert record["steps"] >= 1 and record["plan_failures"] == 0


def test_missing_weights_for_a_learned_planner_is_a_clear_error(tmp_path):
    from diffproj.planners import make_planner

    with pytest.raises(WeightsError, match="does not exist"):
        make_planner("supervised", _pconf(), 8, model=load_planner_model("supervised", tmp_path / "nothing.eqx"))
    bad = tmp_path / "bad.eqx"
    bad.write_bytes(b"not weights")
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(WeightsError, match="not valid JSON"):
        make_planner("self-supervised", _pconf(), 8, model=load_planner_model("self-supervised", bad))


@pytest.mark.parametrize("name", ["self-supervised", "supervised"])
def test_learned_planner_in_one_jit_plans_as_the_composed_path(name, monkeypatch):
    """The one-jit step chooses what the composed path chooses (network, clipping and QP in
    one jit, fetched to the host, then ``Planner.plan_anchors``: ``ProjectionPlanner.plan``),
    with one transfer from the device. Built-in scene two-lane-dense, 10 iterations, batch
    16, seed 7, step 3, the shipped weights.

    float32: the network compiled inside the larger function rounds differently (~1e-7
    relative), and 10 iterations of a non-convex projection amplify that by a factor that
    depends on the CPU and the device count. So the decision is compared exactly (the chosen
    sample), and its trajectory and residual with tolerances derived from diffproj/tolerances.py:
    each float32 path ends within ``projection_dtype_agreement`` x max(1, |xi|) of the exact
    iterate, so the two paths end within twice that of each other; residuals closer than the
    float32 convergence tolerance ``projection_residual`` are the same verdict. Measured: equal
    on the 2-core development VM with 1, 2 and 3 host devices; up to 0.0073 apart in a full
    run on another machine, on coefficients of up to 165 m: 4.4e-5 of the scale, 45 x below
    the bound of 2e-3."""
    from diffproj.planners import make_planner
    from diffproj.planners.base import ProjectionPlanner, Proposal, StepContext
    from diffproj.scene_json import builtin_scenes

    config = _pconf().replace(projection=_pconf().projection.updated(iterations=10))
    planner = make_planner(name, config, 16, model=load_planner_model(name))
    scene = {s.name: s.scene for s in builtin_scenes()}["two-lane-dense"]
    context = StepContext(step=3, dt=0.2, displacement=np.zeros(2))
    planner.reset(7)
    composed = ProjectionPlanner.plan(planner, scene, context)
    planner.reset(7)
    planner.plan(scene, context)  # compile first
    calls = []
    real = jax.device_get
    monkeypatch.setattr(jax, "device_get", lambda x: calls.append(1) or real(x))
    out = planner.plan(scene, context)
    assert len(calls) == 1
    assert out.info["index"] == composed.info["index"]
    tol = tolerances_for("float32")
    scale = max(1.0, float(np.max(np.abs(composed.xi))))
    assert float(np.max(np.abs(np.asarray(out.xi) - np.asarray(composed.xi)))) <= 2 * tol.projection_dtype_agreement * scale
    assert abs(out.residual - composed.residual) <= tol.projection_residual
    assert composed.residual > 0  # the comparison is not between two empty plans
    proposal = planner.anchors(scene, context)
    assert isinstance(proposal, Proposal) and proposal.xi_star.shape == (16, 22) == proposal.lam0.shape


def _small_planner_config():
    """A planner configuration whose every size differs from the default one."""
    from diffproj.config import BasisConfig, BehaviourConfig, PlannerConfig, ProjectionConfig

    return PlannerConfig(basis=BasisConfig(degree=7, num_samples=40), behaviour=BehaviourConfig(num_segments=3),
                         projection=ProjectionConfig().updated(max_obstacles=4, iterations=3, v_max=25.0))


@pytest.mark.parametrize("kind", ["cvae", "mlp"])
def test_model_and_dataset_shapes_follow_the_planner_config(kind):
    from diffproj.learn.data import FIELDS, dataset_fields
    from diffproj.learn.losses import mlp_loss
    from diffproj.learn.observation import to_observation
    from diffproj.scene import make_scene

    pconf = _small_planner_config()
    cfg = TrainConfig(kind=kind, **SMALL_MODEL)
    model = init_model(cfg, pconf)
    mc = model.config
    assert (mc.num_inputs, mc.num_multipliers, mc.observation_size, mc.trajectory_size, mc.v_max) == (
        6, 16, 25, 80, 25.0)
    assert mc.shape_mismatch(pconf) == [] and len(ModelConfig(hidden=16).shape_mismatch(pconf)) == 4
    fields = dataset_fields(pconf)
    assert {k: fields[k][0] for k in ("observation", "mask", "expert", "behaviour", "multipliers", "obstacles")} == {
        "observation": (25,), "mask": (4,), "expert": (80,), "behaviour": (6,), "multipliers": (16,),
        "obstacles": (4, 4)}
    assert FIELDS["observation"][0] == (55,) and FIELDS["expert"][0] == (200,)  # the default configuration's
    scene = make_scene(lanes=(-3.0, 5.0), ego=(9.0, 0.0, 0.0, 0.0), obstacles=[(12.0, 4.0, 11.0, 0.0)],
                       max_obstacles=4)
    obs = jnp.asarray(to_observation(scene, 4)[0], jnp.float32)
    if kind == "cvae":
        mean, _ = model.encode(obs, jnp.zeros(80))
        p, lam = model.decode(mean, obs)
    else:
        p, lam = model(obs)
    assert p.shape == (6,) and lam.shape == (16,)
    loss, _ = mlp_loss(p, lam, scene, Planner(pconf).solver, speed_weight=0.5)
    assert np.isfinite(float(loss))


def test_a_learned_planner_refuses_a_network_of_other_sizes():
    from diffproj.planners import make_planner

    with pytest.raises(ValueError, match="does not fit the planner configuration"):
        make_planner("self-supervised", _small_planner_config(), 8, model=load_planner_model("self-supervised"))


def test_gradcheck_checks_the_training_losses_and_one_residual_sum():
    from diffproj.learn import losses
    from verify import gradcheck

    assert gradcheck.reconstruction_loss is losses.reconstruction_loss
    assert gradcheck.residual_sum_loss is losses.residual_sum_loss
    total = jnp.asarray([[5.0, 1.0, 0.5], [2.0, 0.0, 0.0]])
    np.testing.assert_allclose(losses.residual_sum(total), [1.5, 0.0])  # iterates k >= 1 only
    np.testing.assert_allclose(losses.residual_sum(total[:, :1]), [5.0, 2.0])  # no iterates: the QP output


def test_validation_holds_out_whole_episodes_of_every_road_and_density():
    seeds = np.repeat(np.array([10, 11, 12, 13, 10, 11, 12, 13]), 3)  # two roads x four episodes x 3 rows
    road = np.repeat(np.array([2, 2, 2, 2, 4, 4, 4, 4]), 3)
    data = {"seed": seeds, "observation": np.arange(seeds.size), "road": road}
    train_rows, val_rows = split_rows(data, 0.25)
    assert set(val_rows["seed"]) == {13} and 13 not in set(train_rows["seed"])
    assert set(val_rows["road"]) == {2, 4}  # both roads lose the same episode
    assert train_rows["observation"].size + val_rows["observation"].size == seeds.size
    _, none = split_rows(data, 0.0)
    assert none["observation"].size == 0


def test_training_exports_the_model_with_the_lowest_validation_loss(dataset, tmp_path):
    cfg = TrainConfig(kind="mlp", steps=6, learning_rate=3e-2, **SMALL_MODEL)
    result = train(dataset, tmp_path / "run", cfg, _pconf(), progress=False)
    checked = [(h["step"], h["val_loss"]) for h in result["history"] if "val_loss" in h]
    assert len(checked) == 3
    best_step, best_loss = min(checked, key=lambda sl: sl[1])
    assert result["best"] == {"step": best_step, "val_loss": best_loss}
    on_disk = eqx.tree_deserialise_leaves(tmp_path / "run" / "best.eqx", init_model(cfg, _pconf()))
    a = jax.tree_util.tree_leaves(eqx.filter(on_disk, eqx.is_array))
    b = jax.tree_util.tree_leaves(eqx.filter(result["model"], eqx.is_array))
    assert all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(a, b))
    resumed = train(dataset, tmp_path / "run", cfg, _pconf(), progress=False)  # nothing left: same selection
    assert resumed["best"] == result["best"]


def test_implicit_gradient_option_is_checked_at_the_config():
    with pytest.raises(ValueError, match="TrainConfig.gradient"):
        TrainConfig(gradient="adjoint")
    with pytest.raises(ValueError, match="needs the projection"):
        TrainConfig(gradient="implicit", projection=False)


@pytest.mark.verification
@pytest.mark.parametrize("kind", ["cvae", "mlp"])
def test_one_implicit_step_has_finite_gradients_that_lower_the_loss(dataset, kind):
    cfg = TrainConfig(kind=kind, gradient="implicit", learning_rate=3e-3, **SMALL_MODEL)
    planner = Planner(_pconf())
    model = init_model(cfg, planner.config)
    rows = _batch(dataset)
    key = jax.random.PRNGKey(0)
    value_and_grad = eqx.filter_jit(eqx.filter_value_and_grad(loss_fn, has_aux=True))
    (loss0, _), grads = value_and_grad(model, rows, key, 0.1, planner, cfg)
    leaves = jax.tree_util.tree_leaves(eqx.filter(grads, eqx.is_array))
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in leaves) and sum(float(jnp.sum(jnp.abs(g))) for g in leaves) > 0
    opt = make_optimizer(cfg)
    updates, _ = opt.update(grads, opt.init(eqx.filter(model, eqx.is_array)), eqx.filter(model, eqx.is_array))
    (loss1, _), _ = value_and_grad(eqx.apply_updates(model, updates), rows, key, 0.1, planner, cfg)
    assert float(loss1) < float(loss0)


def test_lane_keeping_term_is_zero_in_the_middle_and_grows_towards_an_edge():
    from diffproj.learn.losses import edge_term

    solver = Planner(_pconf()).solver
    lanes = jnp.asarray([-2.0, 10.0])
    n = solver.basis_config.num_coefficients

    def straight_at(y):  # constant lateral position y: Bernstein coefficients all equal to y
        return jnp.concatenate([jnp.linspace(0.0, 50.0, n), jnp.full(n, y)])

    assert float(edge_term(straight_at(4.0), lanes, solver, 1.0)) == 0.0
    near, on = (float(edge_term(straight_at(y), lanes, solver, 1.0)) for y in (9.5, 10.0))
    np.testing.assert_allclose([near, on], [0.25, 1.0], rtol=1e-5)  # depth into the 1 m band, squared
    assert float(edge_term(straight_at(-2.0), lanes, solver, 1.0)) == pytest.approx(1.0, rel=1e-5)
    g = jax.grad(lambda y: edge_term(straight_at(y), lanes, solver, 1.0))(9.5)
    assert float(g) == pytest.approx(1.0, rel=1e-4)  # d/dy (y - 9)^2 at 9.5


def test_lane_keeping_weight_is_checked_and_adds_a_loss_part(dataset):
    with pytest.raises(ValueError, match="lane_weight"):
        TrainConfig(kind="cvae", lane_weight=1.0)
    with pytest.raises(ValueError, match="lane_weight"):
        TrainConfig(kind="mlp", lane_weight=-1.0)
    planner = Planner(_pconf())
    rows = _batch(dataset)
    cfg = TrainConfig(kind="mlp", lane_weight=10.0, **SMALL_MODEL)
    model = init_model(cfg, planner.config)
    jitted = eqx.filter_jit(loss_fn)
    loss, parts = jitted(model, rows, jax.random.PRNGKey(0), 0.0, planner, cfg)
    plain, plain_parts = jitted(model, rows, jax.random.PRNGKey(0), 0.0, planner, cfg.replace(lane_weight=0.0))
    assert "edge" in parts and "edge" not in plain_parts
    np.testing.assert_allclose(float(loss), float(plain) + 10.0 * float(parts["edge"]), rtol=1e-5)


def test_meta_cost_objective_is_the_selection_meta_cost_of_the_last_iterate(dataset):
    """The paper's self-supervised loss: per sample, c_res of the K-th iterate plus w times the
    selection's speed deviation of that iterate (``selection.meta_cost``), recomputed here from
    the projection's own output; checked at the config and one step lowers it."""
    from diffproj.learn.losses import behaviour_anchor
    from diffproj.learn.train import _scenes
    from diffproj.config import SelectionConfig
    from diffproj.selection import meta_cost

    assert TrainConfig(kind="mlp").objective == "meta-cost"  # what the shipped MLP was trained with
    with pytest.raises(ValueError, match="objective"):
        TrainConfig(kind="mlp", objective="mean")
    with pytest.raises(ValueError, match="meta_weight"):
        TrainConfig(kind="mlp", objective="meta-cost", meta_weight=-0.1)
    planner = Planner(_pconf())
    rows = _batch(dataset)
    cfg = TrainConfig(kind="mlp", objective="meta-cost", meta_weight=0.05, learning_rate=3e-3, **SMALL_MODEL)
    model = init_model(cfg, planner.config)
    loss, parts = eqx.filter_jit(loss_fn)(model, rows, jax.random.PRNGKey(0), 0.0, planner, cfg)
    assert set(parts) == {"residual", "speed_deviation_l2"}
    p, lam = jax.vmap(model)(rows["observation"])
    solver = planner.solver

    def one(pp, ll, sc):
        xi_star, sc = behaviour_anchor(pp, sc, solver)
        state = solver.run(xi_star, sc, lam0=ll, iterations=cfg.unroll)
        return meta_cost(state.xi[None], state.history.total[-1][None], sc.v_des,
                         SelectionConfig(speed_weight=0.05), solver.basis_config)[0]

    expected = jnp.mean(jax.vmap(one)(p, lam, _scenes(rows)))
    # float32, two code paths (the jitted loss and this composition) that fuse the 3 unrolled
    # iterations differently: each c_res sums about 1,300 squared rows (10 obstacle slots x 100
    # samples, speed, acceleration, lanes) in another order, worst case m u = 1,300 x 6e-8 =
    # 7.8e-5 relative per sum, carried on by the iterations: rtol 2e-4 (measured 1.1e-5 on the
    # AVX2 host, below 1e-5 on the AVX-512 host)
    np.testing.assert_allclose(float(loss), float(expected), rtol=2e-4)
    assert float(parts["residual"]) > 0 and float(parts["speed_deviation_l2"]) > 0
    value_and_grad = eqx.filter_jit(eqx.filter_value_and_grad(loss_fn, has_aux=True))
    (loss0, _), grads = value_and_grad(model, rows, jax.random.PRNGKey(0), 0.0, planner, cfg)
    opt = make_optimizer(cfg)
    updates, _ = opt.update(grads, opt.init(eqx.filter(model, eqx.is_array)), eqx.filter(model, eqx.is_array))
    (loss1, _), _ = value_and_grad(eqx.apply_updates(model, updates), rows, jax.random.PRNGKey(0), 0.0, planner, cfg)
    assert float(loss1) < float(loss0)


def test_detached_iterations_continue_one_run_and_stop_the_gradient(dataset):
    """``detached`` = D: the loss is the meta-cost after D + K iterations of one run (one penalty
    ramp over D + K, recomputed here as a single run), its gradient reaches the inputs through
    the last K iterations' anchor, and the multipliers, which act only at the start, get none."""
    from diffproj.learn.losses import behaviour_anchor
    from diffproj.learn.train import _scenes
    from diffproj.config import SelectionConfig
    from diffproj.selection import meta_cost

    with pytest.raises(ValueError, match="detached"):
        TrainConfig(kind="mlp", detached=-1)
    with pytest.raises(ValueError, match="detached"):
        TrainConfig(kind="mlp", detached=4, projection=False)
    with pytest.raises(ValueError, match="detached"):
        TrainConfig(kind="mlp", detached=4, gradient="implicit")
    planner = Planner(_pconf())
    rows = _batch(dataset)
    cfg = TrainConfig(kind="mlp", objective="meta-cost", meta_weight=0.05, detached=4, **SMALL_MODEL)
    model = init_model(cfg, planner.config)
    loss, _ = eqx.filter_jit(loss_fn)(model, rows, jax.random.PRNGKey(0), 0.0, planner, cfg)
    p, lam = jax.vmap(model)(rows["observation"])
    solver = planner.solver

    def one(pp, ll, sc):
        xi_star, sc = behaviour_anchor(pp, sc, solver)
        state = solver.run(xi_star, sc, lam0=ll, iterations=cfg.detached + cfg.unroll)
        return meta_cost(state.xi[None], state.history.total[-1][None], sc.v_des,
                         SelectionConfig(speed_weight=0.05), solver.basis_config)[0]

    expected = jnp.mean(jax.vmap(one)(p, lam, _scenes(rows)))
    # the same float32 iterations split into two scans (4 + 3) against one scan of 7: the tolerance
    # of the meta-cost test above (2e-4 relative) for the reordered sums of c_res
    np.testing.assert_allclose(float(loss), float(expected), rtol=2e-4)
    grads = eqx.filter_jit(eqx.filter_grad(lambda m: loss_fn(m, rows, jax.random.PRNGKey(0), 0.0, planner, cfg)[0]))(model)
    head = np.asarray(grads.net.head.weight)
    assert np.all(np.isfinite(head))
    assert np.abs(head[:8]).sum() > 0  # the 8 behavioural inputs
    assert np.abs(head[8:]).sum() == 0  # the 22 multipliers: no gradient through the detached start
