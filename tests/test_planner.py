import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffproj.behaviour import default_grid
from diffproj.cli import main
from diffproj.config import PlannerConfig, ProjectionConfig, SelectionConfig
from diffproj.feasibility import InfeasibleSceneError
from diffproj.planner import Planner
from diffproj.scene import make_scene
from diffproj.selection import select

SMALL = PlannerConfig(projection=ProjectionConfig().updated(iterations=20))


def test_default_grid_covers_speeds_and_lanes(easy_scene):
    grid = default_grid(easy_scene, 1000)
    assert grid.shape == (1000, 8)
    assert grid[:, 0].min() == pytest.approx(4.0) and grid[:, 0].max() == pytest.approx(36.0)
    assert grid[:, 4].min() == pytest.approx(-3.0) and grid[:, 4].max() == pytest.approx(7.0)
    assert default_grid(easy_scene, 7).shape[0] <= 7


def test_meta_cost_rule_prefers_low_residual_then_speed():
    from diffproj.basis import make_basis

    n = 11
    T = make_basis().horizon
    ramp = np.arange(n) / (n - 1) * T
    xi = np.zeros((4, 2 * n))
    for i, v in enumerate([10.0, 19.0, 21.0, 30.0]):
        xi[i, :n] = v * ramp  # constant speed v
    residual = np.array([0.0, 0.5, 0.0, 0.0])
    sel = select(jnp.asarray(xi), jnp.asarray(residual), jnp.asarray(20.0), SelectionConfig(rule="meta-cost", top_k=3))
    assert set(np.asarray(sel.top).tolist()) == {0, 2, 3}
    assert int(sel.index) == 2  # 19 m/s has residual 0.5 and is not in the top 3
    assert np.isinf(np.asarray(sel.cost)[1])


def test_meta_cost_rule_breaks_ties_among_feasible_samples_by_meta_cost():
    from diffproj.basis import make_basis

    n = 11
    ramp = np.arange(n) / (n - 1) * make_basis().horizon
    speeds = [4.0, 6.0, 8.0, 10.0, 20.0, 30.0]
    xi = np.zeros((len(speeds), 2 * n))
    for i, v in enumerate(speeds):
        xi[i, :n] = v * ramp
    residual = np.full(len(speeds), 0.005)  # all feasible: top-2 alone keeps samples 0 and 1
    sel = select(jnp.asarray(xi), jnp.asarray(residual), jnp.asarray(20.0), SelectionConfig(rule="meta-cost", top_k=2))
    assert int(sel.index) == 4
    strict = select(jnp.asarray(xi), jnp.asarray(residual), jnp.asarray(20.0),
                    SelectionConfig(rule="meta-cost", top_k=2, feasible_residual=0.0))
    assert int(strict.index) == 1


def test_plan_end_to_end(easy_scene):
    planner = Planner(SMALL)
    grid = default_grid(easy_scene, 64).astype(np.float32)
    B = grid.shape[0]
    out = planner.plan(easy_scene, grid)
    assert out.xi.shape == (B, 22) and out.xi.dtype == jnp.float32
    assert out.history.total.shape == (B, 21)
    idx = int(out.selection.index)
    kth = float(np.sort(np.asarray(out.residual.total))[planner.config.selection.top_k - 1])
    assert float(out.residual.total[idx]) <= max(kth, planner.config.selection.feasible_residual)
    assert np.all(np.isfinite(np.asarray(out.chosen)))


@pytest.mark.parametrize("bad, match", [
    (np.zeros((4, 7)), r"shape \(B, 8\)"),
    (np.full((4, 8), np.nan), "NaN"),
    (np.zeros((0, 8)), "B >= 1"),
])
def test_plan_rejects_bad_behaviours(easy_scene, bad, match):
    with pytest.raises(ValueError, match=match):
        Planner(SMALL).plan(easy_scene, bad)


def test_plan_rejects_infeasible_and_bad_scenes(easy_scene):
    crash = make_scene(lanes=(-3.0, 3.0), obstacles=[(1.0, 0.0, 10.0, 0.0)])
    with pytest.raises(InfeasibleSceneError, match="obstacle 0"):
        Planner(SMALL).plan(crash, np.zeros((2, 8)), name="crash")
    out = Planner(SMALL).plan(crash, np.ones((2, 8)), require_feasible=False)  # MPC fallback
    assert np.all(np.isfinite(np.asarray(out.xi)))
    nan_scene = easy_scene._replace(ego=np.array([np.nan, 0, 0, 0]))
    with pytest.raises(ValueError, match="ego"):
        Planner(SMALL).plan(nan_scene, np.ones((2, 8)))
    with pytest.raises(ValueError, match="lam0"):
        Planner(SMALL).plan(easy_scene, np.ones((2, 8)), lam0=np.zeros((2, 21)))


def test_cli_plan_json(tmp_path, capsys):
    scenes = {"scenes": [
        {"name": "ok", "lanes": {"lower": -3.0, "upper": 7.0}, "ego": {"vx": 10.0, "vy": 0.0},
         "obstacles": [{"x": 25.0, "y": 0.0, "vx": 8.0, "vy": 0.0}]},
        {"name": "crash", "lanes": {"lower": -3.0, "upper": 3.0}, "ego": {"vx": 10.0, "vy": 0.0},
         "obstacles": [{"x": 1.0, "y": 0.0, "vx": 8.0, "vy": 0.0}]},
        {"name": "broken", "lanes": {"lower": 3.0, "upper": -3.0}, "ego": {"vx": 10.0, "vy": 0.0}},
    ]}
    path = tmp_path / "scenes.json"
    path.write_text(json.dumps(scenes))
    out = tmp_path / "out.json"
    code = main(["plan", "--scenes", str(path), "--iterations", "5", "--batch", "40", "--json", str(out), "--quiet"])
    # the broken scene is skipped (bad input: exit 2); the infeasible-start one is planned
    assert code == 2
    records = [json.loads(line) for line in out.read_text().splitlines()]
    result = {r["scene"]: r for r in records}
    assert [r["status"] for r in records] == ["skipped", "ok", "infeasible_start"]
    assert result["crash"]["infeasible_start"][0]["obstacle"] == 0
    rec = result["ok"]
    assert rec["batch"] == 40 and len(rec["trajectory"]["x"]) == 100
    assert set(rec["chosen_residual"]) == {"obstacle", "velocity", "acceleration", "lane", "total"}
    assert rec["residual_batch"]["median"] <= rec["residual_batch"]["p90"]
    err = capsys.readouterr().err
    assert "broken" in err and "lanes" in err


def test_cli_builtin_scenes_float64(tmp_path):
    out = tmp_path / "o.json"
    try:
        assert main(["plan", "--iterations", "3", "--batch", "20", "--dtype", "float64", "--json", str(out), "--quiet"]) == 0
    finally:
        jax.config.update("jax_enable_x64", False)
    result = [json.loads(line) for line in out.read_text().splitlines()]
    assert len(result) >= 5 and all(r["dtype"] == "float64" and r["status"] == "ok" for r in result)


@pytest.mark.parametrize("warm", [False, True], ids=["cold", "warm-anchor"])
def test_grid_step_in_one_jit_plans_as_the_host_qp_path(warm):
    """MPC-Grid's step runs QP, warm anchor, projection and selection in one jit
    (``_plan_behaviour_jit`` in ``ProjectionPlanner.plan``); it picks the same plans as solving the QP on
    the host first and projecting the anchors (the path it replaced), step after step."""
    from diffproj.planners.base import Proposal, StepContext
    from diffproj.planners.grid import GridConfig, GridPlanner
    from diffproj.scene_json import builtin_scenes

    class HostQP(GridPlanner):
        def anchors(self, scene, context):
            p = super().anchors(scene, context).behaviour
            return Proposal(np.asarray(self.planner.qp.solve(p, np.asarray(scene.ego, np.float64))))

    scene = next(s for s in builtin_scenes() if s.name == "four-lane-dense").scene
    config = PlannerConfig(projection=ProjectionConfig().updated(iterations=20))
    one, host = (cls(config, 64, grid=GridConfig(warm_start=warm)) for cls in (GridPlanner, HostQP))
    one.reset(0), host.reset(0)
    context = StepContext(step=0, dt=0.2, displacement=np.array([2.0, 0.0]))
    for _ in range(3):
        a, b = one.plan(scene, context), host.plan(scene, context)
        # the decision: the same sample chosen, the same plan. The other candidates are not
        # compared: 20 float32 iterations of a non-convex projection amplify rounding
        # differences (the batch split across host devices changes them), so some unchosen
        # samples end elsewhere (measured with 3 host devices: 29 of 1320 values, up to 2.2 m)
        assert a.info["index"] == b.info["index"]
        np.testing.assert_allclose(a.xi, b.xi, rtol=0, atol=1e-5)
        k = a.info["index"]
        np.testing.assert_allclose(a.candidates[k], b.candidates[k], rtol=0, atol=1e-4)
