"""The verification toolkit's quick subset, in the default test run (not marked
``verification``): the independent judge against diffproj's definitions, references that do
not depend on diffproj, compare's verdicts that do not trust a solver's word, a deliberately
broken basis / obstacle prediction / boundary row in diffproj failing the verification, and
the Hypothesis profile following the marker.

The full comparison is ``python -m reference.compare`` (docs/convergence.md); the long
checks are ``pytest -m verification``.
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffproj.basis
import diffproj.obstacles
import diffproj.projection
import diffproj.projection.problem
import diffproj.qp
from diffproj.config import ProjectionConfig
from diffproj.projection import ProjectionSolver
from diffproj.qp import BehaviouralQP, qp_matrices
from diffproj.scene import make_scene
from diffproj.scene_json import SceneSpec
from reference import compare
from reference.multistart import nonconvex_reference, obstacle_free_reference
from reference.scoring import ReferenceStore, compare_scene, summarise
from reference.starts import fit, lane_centres, problem_starts
from reference.suite import builtin_suite
from verify import judge as J
from verify import tolerances_reference as TOL
from verify.kkt import projection_kkt_residual

CFG = ProjectionConfig()
ITERATIONS = 300  # the ADMM alone on the easy scenes below converges well within these


def _anchors(scene, P):
    with jax.enable_x64(True):
        return np.asarray(jax.vmap(lambda p: BehaviouralQP().solve(p, jnp.asarray(scene.ego, jnp.float64)))(
            jnp.asarray(P, jnp.float64)))


# ---------------------------------------------------------------- the judge against diffproj
def test_judge_definitions_match_diffproj(x64):
    """Bernstein basis from the polynomial formula, boundary rows, QP cost and constant-velocity
    obstacles, written independently in verify/judge.py, against diffproj's (rounding only:
    the two evaluate the same polynomials in different orders)."""
    B, D = J.basis(), diffproj.basis.make_basis()
    for ours, theirs in zip((B.t, B.W, B.Wd, B.Wdd), (D.t, D.W, D.Wd, D.Wdd)):
        assert np.max(np.abs(ours - theirs)) <= 1e-12 * max(1.0, np.max(np.abs(theirs)))
    mats = qp_matrices()
    np.testing.assert_allclose(J.equality_matrix(), mats.A, rtol=0, atol=1e-12)
    Q, L = J.qp_cost_matrices()
    np.testing.assert_allclose(Q, mats.Q, rtol=0, atol=1e-12 * np.max(np.abs(mats.Q)))
    np.testing.assert_allclose(L, mats.L, rtol=0, atol=1e-12 * np.max(np.abs(mats.L)))
    scene = builtin_suite(samples_per_scene=1)[3].scene
    xo, yo = J.obstacle_centres(scene, B.t)
    mask = np.asarray(scene.mask) > 0
    dx, dy = diffproj.obstacles.predict_obstacles(np.asarray(scene.obstacles)[mask], B.t)
    np.testing.assert_array_equal(xo, dx)
    np.testing.assert_array_equal(yo, dy)


def test_judge_agrees_with_the_solver_residual_on_which_rows_are_violated(x64):
    """On random trajectories the judge and diffproj's residual (c_res's parts) see the same
    violated rows: a row is violated by the judge exactly where its residual is non-zero."""
    rng = np.random.default_rng(0)
    scene = make_scene(lanes=(-3.0, 7.0), ego=(10.0, 0.0, 0.0, 0.0),
                       obstacles=[(25.0, 0.0, 8.0, 0.0), (-20.0, 4.0, 12.0, 0.0)])
    solver = ProjectionSolver(CFG)
    P = np.concatenate([rng.uniform(0.0, 40.0, (40, 4)), rng.uniform(-6.0, 10.0, (40, 4))], axis=1)
    xs = _anchors(scene, P)
    res = jax.vmap(lambda x: solver.residuals(x, scene))(jnp.asarray(xs))
    groups = {"obstacle": ("obstacle",), "velocity": ("speed_max",), "acceleration": ("acceleration",),
              "lane": ("lane_upper", "lane_lower")}
    seen = {k: 0 for k in groups}
    for i, x in enumerate(xs):
        v = J.judge(x, scene, CFG, xi_star=x)
        assert v.equality <= 1e-12  # the QP meets the boundary rows
        for field, names in groups.items():
            theirs = float(getattr(res, field)[i])
            ours = max(v.groups[n] for n in names)
            assert (theirs > 1e-9) == (ours > 1e-9), (i, field, theirs, ours)
            seen[field] += ours > 1e-9
    assert min(seen.values()) >= 1, seen  # every kind of row was violated somewhere


def test_judge_flags_each_kind_of_violation():
    n, T = J.basis().num_coefficients, J.basis().horizon
    line = lambda v, y0: np.concatenate([v * T * np.arange(n) / (n - 1), np.full(n, y0)])  # noqa: E731
    scene = make_scene(lanes=(-2.0, 3.0), ego=(10.0, 0.0, 0.0, 0.0))
    good = J.judge(line(10.0, 0.0), scene, CFG)
    assert good.feasible and good.violation == 0.0 and good.equality <= 1e-14
    fast = J.judge(line(31.0, 0.0), make_scene(lanes=(-2.0, 3.0), ego=(31.0, 0.0, 0.0, 0.0)), CFG)
    assert not fast.feasible and fast.groups["speed_max"] == pytest.approx(1.0, abs=1e-9)
    shifted = J.judge(line(10.0, 0.0) + np.r_[np.zeros(n), np.full(n, 0.5)], scene, CFG)
    assert shifted.groups["equality"] == pytest.approx(0.5 / 10.0)  # y(0) = 0.5, max |b| = 10
    assert shifted.violation == 0.0 and not shifted.feasible  # only the boundary row is broken
    car = make_scene(lanes=(-2.0, 3.0), ego=(10.0, 0.0, 0.0, 0.0), obstacles=[(40.0, 0.0, 5.0, 0.0)])
    hit = J.judge(line(10.0, 0.0), car, CFG)  # 10 m/s into a car doing 5: contact at t = 8 s
    assert not hit.feasible and hit.groups["obstacle"] == pytest.approx(1.0, abs=1e-3)
    f32_v, f32_e = J.tolerances("float32")
    assert (f32_v, f32_e) == (TOL.JUDGE_VIOLATION["float32"], TOL.JUDGE_EQUALITY["float32"])


# ---------------------------------------------------------------- references independent of diffproj
@pytest.fixture
def diffproj_disabled(monkeypatch):
    """diffproj's basis, QP matrices and obstacle prediction raise when called."""
    def boom(*args, **kwargs):
        raise AssertionError("diffproj's problem definition was used")

    for module, name in ((diffproj.basis, "make_basis"), (diffproj.basis, "bernstein_matrices"),
                         (diffproj.qp, "qp_matrices"), (diffproj.obstacles, "predict_obstacles"),
                         (diffproj.projection.problem, "predict_obstacles")):
        monkeypatch.setattr(module, name, boom)


def test_references_and_judges_never_use_diffprojs_definitions(x64, diffproj_disabled):
    scene = make_scene(lanes=(-3.0, 7.0), ego=(12.0, 0.0, 0.0, 0.0), obstacles=[(25.0, 0.0, 8.0, 0.0)])
    b = J.equality_rhs(scene.ego)
    t = J.basis().t
    xi_star = fit(12.0 * t, 0.0 * t, scene.ego)  # straight on at 12 m/s: into the car doing 8
    assert J.judge(xi_star, scene, CFG).groups["obstacle"] > 0.1
    ref = nonconvex_reference(xi_star, scene, CFG, max_wall_time_s=10.0)
    assert ref.solved and J.judge(ref.xi, scene, CFG).feasible
    kkt = projection_kkt_residual(ref.xi, xi_star, scene, CFG)
    assert kkt["stationarity"] <= TOL.IPOPT_KKT_STATIONARITY and kkt["num_active"] >= 1
    free = make_scene(lanes=(-3.0, 3.0), ego=(12.0, 0.0, 0.0, 0.0))
    f = obstacle_free_reference(xi_star, free, CFG)
    assert f.solved and f.source == "socp" and np.allclose(J.equality_matrix() @ f.xi, b, atol=1e-7)


def test_starts_meet_the_boundary_rows_and_cover_every_lane():
    scene = make_scene(lanes=(-5.0, 9.0), ego=(10.0, 0.5, 1.0, 0.0),
                       obstacles=[(20.0, 0.0, 8.0, 0.0), (-15.0, 4.0, 12.0, 0.0)])
    np.testing.assert_allclose(lane_centres(scene.lanes), [-4.0, 0.0, 4.0, 8.0])
    np.testing.assert_allclose(lane_centres((-3.0, 3.0)), [-2.0, 2.0])
    np.testing.assert_allclose(lane_centres((-0.5, 0.5)), [0.0])
    anchor = np.zeros(22)
    starts = problem_starts(anchor, scene)
    labels = [s.label for s in starts]
    assert labels[:2] == ["anchor", "brake"] and len(set(labels)) == len(labels)
    for c in ("-4.0", "+0.0", "+4.0", "+8.0"):
        assert f"lane {c} cruise" in labels and f"lane {c} anchor" in labels
    for s in starts[1:]:
        assert J.judge(s.xi, scene, CFG).equality <= 1e-10, s.label
    B = J.basis()
    lane8 = starts[labels.index("lane +8.0 cruise")].xi
    assert abs(B.W[-1] @ lane8[11:] - 8.0) < 0.1  # ends in that lane


def test_reference_retries_and_reports_no_reference(monkeypatch, x64):
    """A failing or inaccurate reference solver is retried with other settings, then counted
    as "no reference" (never as a failure of the solver under test)."""
    import reference.socp as socp
    from reference.socp import SOCPResult

    scene = make_scene(lanes=(-3.0, 3.0), ego=(12.0, 0.0, 0.0, 0.0))
    xi_star = _anchors(scene, np.array([[38.0] * 4 + [0.0, 5.0, -5.0, 0.0]]))[0]
    real = socp.solve_projection_socp
    calls = []

    def inaccurate_first(*args, options=None, **kwargs):
        calls.append(options)
        out = real(*args, options=options, **kwargs)
        return out._replace(status="optimal_inaccurate", success=False) if len(calls) == 1 else out

    monkeypatch.setattr(socp, "solve_projection_socp", inaccurate_first)
    ref = obstacle_free_reference(xi_star, scene, CFG)
    assert ref.solved and ref.source == "socp-retry" and calls[1] is not None
    monkeypatch.setattr(socp, "solve_projection_socp",
                        lambda *a, **k: SOCPResult(None, float("nan"), "solver_error", False, 0, 0.0))
    ref = obstacle_free_reference(xi_star, scene, CFG)
    assert ref.solved and ref.source == "ipopt"  # the convex problem's Ipopt optimum
    import reference.multistart as ms

    monkeypatch.setattr(ms, "solve_projection_ipopt", lambda *a, **k: real_fail(*a, **k))
    ref = obstacle_free_reference(xi_star, scene, CFG)
    assert not ref.solved and ref.status == "no_reference"


def real_fail(xi_star, scene, config, **kwargs):
    from reference.ipopt import solve_projection_ipopt

    return solve_projection_ipopt(xi_star, scene, config, max_wall_time_s=1e-4)  # "time_limit"


def test_reference_store_round_trip(tmp_path, x64):
    scene = make_scene(lanes=(-3.0, 3.0), ego=(12.0, 0.0, 0.0, 0.0))
    xi_star = _anchors(scene, np.array([[20.0] * 4 + [0.0] * 4]))[0]
    path = tmp_path / "refs.jsonl"
    store = ReferenceStore(path)
    ref = obstacle_free_reference(xi_star, scene, CFG)
    key = ReferenceStore.key(xi_star, scene, CFG, "obstacle_free", (10.0, 3000))
    assert key != ReferenceStore.key(xi_star, scene, CFG.updated(v_max=29.0), "obstacle_free", (10.0, 3000))
    store.put(key, ref)
    with path.open("a") as fh:
        fh.write('{"torn": ')  # an interrupted run's last line
    again = ReferenceStore(path).get(key)
    assert again.status == ref.status and again.objective == ref.objective
    np.testing.assert_array_equal(again.xi, ref.xi)
    # last-bit differences of the anchor (another machine's matmul) find the same key
    nudged = np.nextafter(xi_star, np.inf)
    assert ReferenceStore.key(nudged, scene, CFG, "obstacle_free", (10.0, 3000)) == key


def test_a_stored_reference_is_used_only_if_the_judge_accepts_it(tmp_path, x64):
    """A store saves time and cannot change a verdict: a reference whose xi breaks a bound, or
    whose objective is not 1/2 ||xi - xi*||^2, is rejected (and the caller solves again)."""
    scene = make_scene(lanes=(-3.0, 3.0), ego=(12.0, 0.0, 0.0, 0.0))
    xi_star = _anchors(scene, np.array([[20.0] * 4 + [0.0] * 4]))[0]
    ref = obstacle_free_reference(xi_star, scene, CFG)
    key = ReferenceStore.key(xi_star, scene, CFG, "obstacle_free", (10.0, 3000))
    for tamper in ("xi", "objective"):
        store = ReferenceStore(tmp_path / f"{tamper}.jsonl")
        store.put(key, ref)
        rec = store.entries[key]
        if tamper == "xi":  # the lateral coefficients moved 5 m: off the road
            rec["xi"] = [v + (5.0 if i >= len(rec["xi"]) // 2 else 0.0) for i, v in enumerate(rec["xi"])]
        else:
            rec["objective"] = 0.5 * rec["objective"]
        assert store.get(key, xi_star, scene, CFG) is None
        assert store.rejected == 1 and store.reused == 0
    good = ReferenceStore()
    good.put(key, ref)
    assert good.get(key, xi_star, scene, CFG).objective == ref.objective and good.rejected == 0


def test_shipped_suite_references_are_found_and_judge_accepted(x64):
    """The built-in suite's anchors, made here as compare makes them, find their shipped
    references (reference/data/suite_references.jsonl) by key, and the judge accepts every
    one of them for its problem (``ReferenceStore.get`` with the problem: feasible, objective
    1/2 ||xi - xi*||^2)."""
    from reference.scoring import SUITE_REFERENCES, drawn_behaviours

    store = ReferenceStore(None, seeds=(SUITE_REFERENCES,))
    limits = (float(TOL.IPOPT_MAX_WALL_TIME_S), int(TOL.IPOPT_MAX_ITER))
    config = ProjectionConfig().updated(iterations=1000)
    found = 0
    for spec in builtin_suite(samples_per_scene=4):
        scene = spec.scene
        kind = "nonconvex" if np.sum(scene.mask) > 0 else "obstacle_free"
        for x in _anchors(scene, drawn_behaviours(spec, 4, 0)):
            key = ReferenceStore.key(x, scene, config, kind, limits)
            if key in store.entries:
                found += store.get(key, x, scene, config) is not None
    assert store.rejected == 0
    # the shipped file holds the first-pass references of 213 of the suite's 216 problems (measured);
    # the margin of 8 allows for keys that round differently on another machine
    assert found >= 205, found


# ---------------------------------------------------------------- compare never trusts a solver's word
CAR = {"name": "car-ahead", "lanes": {"lower": -3.0, "upper": 7.0}, "ego": {"vx": 10.0, "vy": 0.0},
       "obstacles": [{"x": 25.0, "y": 0.0, "vx": 8.0, "vy": 0.0}],
       "behaviour": [{"speeds": [10, 10, 10, 10], "offsets": [0, 0, 0, 0]},
                     {"speeds": [12, 12, 12, 12], "offsets": [0, 2, 4, 4]}]}  # both anchors hit the car


def anchors_with_zero_residual(xi_star, scene, iterations, config):
    """A plug-in that returns the anchors unchanged and claims c_res = 0."""
    return np.array(xi_star, copy=True), np.zeros(xi_star.shape[0])


def test_a_solvers_own_residual_is_not_a_verdict(tmp_path, capsys):
    path = tmp_path / "car.json"
    path.write_text(json.dumps({"scenes": [CAR]}))
    rc = compare.main(["--quiet", "--mode", "solver", "--scenes", str(path), "--references", str(tmp_path / "r.jsonl"),
                       "--solver", f"{__name__}:anchors_with_zero_residual"])
    out = capsys.readouterr().out
    assert rc == 1, out
    assert "converged 0, converged and within 1.05 x the reference 0 (0.0 % of 2)" in out
    assert "[FAILED] 0 of 2 obstacle samples with a reference" in out
    # the same problems with diffproj's ADMM, which does move the anchors: converged by the judge
    rc = compare.main(["--quiet", "--mode", "solver", "--scenes", str(path), "--references", str(tmp_path / "r.jsonl"),
                       "--solver", "diffproj", "--iterations", str(ITERATIONS)])
    out = capsys.readouterr().out
    assert "obstacle samples with a reference: 2; converged 2," in out, out


def test_the_planner_mode_table_judges_the_production_projection(tmp_path, capsys):
    """``--mode planner``: Planner.project as the planners run it (float32, planner mode, the
    paper and cpu presets' planning steps, restarts), judged with float32 bounds against the
    same references; no solver table. Its answers are the production projection's, whatever
    ``--solver`` says."""
    from reference.scoring import production_projection

    path = tmp_path / "car.json"
    path.write_text(json.dumps({"scenes": [CAR]}))
    out_json = tmp_path / "out.jsonl"
    rc = compare.main(["--quiet", "--mode", "planner", "--scenes", str(path), "--json", str(out_json),
                       "--references", str(tmp_path / "r.jsonl"), "--solver", f"{__name__}:anchors_with_zero_residual"])
    out = capsys.readouterr().out
    assert rc in (0, 1), out  # 1 only if a goal of the production table is missed
    assert "Production table, paper preset: Planner.project, float32" in out and "Solver table" not in out
    rec = json.loads(out_json.read_text().splitlines()[0])
    summary = json.loads(out_json.with_name(out_json.name + ".summary.json").read_text())
    assert summary["production"]["obstacle_samples_with_reference"] == 2
    assert summary["production_cpu"]["obstacle_samples_with_reference"] == 2
    assert "Production table, paper preset" in out and "Production table, cpu preset" in out
    from diffproj.scene_json import load_scenes

    spec = load_scenes(str(path)).specs[0]
    for key, preset in (("production", "paper"), ("production_cpu", "cpu")):
        run = production_projection(spec.scene, spec.behaviour, CFG, preset)
        xi, xs = run.xi, run.xi_star
        assert xi.dtype == np.float32 and xi.shape == (2, 22)
        for j, s in enumerate(rec["samples"]):
            assert "converged" not in s  # no solver table
            v = J.judge(xi[j], spec.scene, CFG, dtype="float32", xi_star=np.asarray(xs[j], np.float64))
            assert s[key]["feasible"] == v.feasible
            assert s[key]["judge"]["violation"] == pytest.approx(v.violation, rel=1e-3, abs=1e-6)
        # the whole batch, judged row by row: the rows of a grid planning step, the safety
        # candidates in the rows before the last
        batch = rec["production_batch"][key]
        assert run.batch_xi.shape == (TOL.PRODUCTION_PRESETS[preset][0], 22)
        assert run.safety_rows == tuple(range(run.batch_xi.shape[0] - 4, run.batch_xi.shape[0] - 1))
        ok = [J.judge(x, spec.scene, CFG, dtype="float32").feasible for x in run.batch_xi]
        assert batch == {"rows": len(ok), "feasible_rows": sum(ok),
                         "safety_feasible": sum(ok[r] for r in run.safety_rows)}
        assert summary[key]["batches"]["scenes"] == 1
        assert summary[key]["batches"]["with_feasible_plan"] == int(sum(ok) > 0)


def test_the_production_presets_are_the_planning_steps():
    """The production tables' (batch, iterations) are the presets' planning steps."""
    from diffproj.sim.config import PRESETS

    assert TOL.PRODUCTION_PRESETS == {name: (p.batch, p.iterations) for name, p in PRESETS.items()}
    assert TOL.PRODUCTION_CHANGES == {name: p.projection_changes for name, p in PRESETS.items()}
    assert set(TOL.PRODUCTION_FEASIBLE) == set(PRESETS)


def test_the_production_config_is_the_presets_and_a_probe_changes_only_what_it_names():
    """The production projection takes the preset's iterations and penalties over the caller's
    config (the paper preset's 500 / 500, the cpu preset's none); ``iterations=`` and
    ``changes=`` (benchmarks/production_penalty.py) replace those and nothing else: the
    problem stays the caller's, planner mode stays on."""
    from reference.scoring import production_config

    cfg = CFG.updated(rho_obstacle=300.0, rho_velocity=50.0)
    paper = production_config(cfg, "paper")
    assert (paper.admm.rho_obstacle, paper.admm.rho_acceleration, paper.admm.rho_velocity) == (500.0, 500.0, 50.0)
    cpu = production_config(cfg, "cpu")
    assert (cpu.admm.rho_obstacle, cpu.admm.rho_acceleration) == (300.0, cfg.admm.rho_acceleration)
    for preset, (_, iterations) in TOL.PRODUCTION_PRESETS.items():
        assert production_config(cfg, preset).admm.iterations == iterations
        probe = production_config(cfg, preset, iterations=7, changes=())
        assert probe.admm.iterations == 7 and probe.admm == cfg.admm.replace(iterations=7)
        assert probe.execution.history is False and probe.problem == cfg.problem
        assert production_config(cfg, preset, changes=(("rho_lane", 9.0),)).admm.rho_lane == 9.0


def test_the_production_batch_is_a_grid_planning_steps_batch():
    """The production table's batch is what a grid planning step projects: the judged inputs
    first, clipped to their ranges as every sampler clips its inputs (speeds to [0, v_max],
    offsets to the lanes), then the grid planner's road grid, with the safety candidates in the
    rows before the last (``Planner.place_rows``)."""
    from diffproj.behaviour import clip_behaviour, road_grid
    from diffproj.safety import safety_behaviours
    from reference.scoring import production_batch

    # two lanes (centres 0 and 4 m), a car 25 m ahead in the ego's lane at 8 m/s
    scene = make_scene(lanes=(-1.0, 5.0), ego=(10.0, 0.0, 0.0, 0.0), obstacles=[(25.0, 0.0, 8.0, 0.0)])
    judged = np.array([[10.0] * 4 + [0.0] * 4, [35.0, 12.0, -1.0, 12.0, 0.0, 9.0, -5.0, 2.0]])
    batch, safety, clipped = production_batch(scene, judged, CFG, size=1000)
    assert batch.shape == (1000, 8) and clipped.tolist() == [False, True]
    np.testing.assert_array_equal(batch[1], [30.0, 12.0, 0.0, 12.0, 0.0, 5.0, -1.0, 2.0])
    grid = clip_behaviour(road_grid(scene, 998, CFG.problem.v_max), scene.lanes, CFG.problem.v_max, 4)
    assert grid.shape == (980, 8)  # 20 speeds x 49 offsets: the grid's rows repeat to fill the batch
    np.testing.assert_array_equal(batch[2:], grid[np.arange(998) % 980])
    np.testing.assert_array_equal(safety, safety_behaviours(scene))
    assert np.isclose(safety[0, 0], 8.0) and safety[2, 0] == 0.0  # follow the car ahead at 8 m/s; stop
    # a batch with no room besides the judged rows has no safety candidates
    assert production_batch(scene, judged, CFG, size=2)[1] is None


# ---------------------------------------------------------------- a broken diffproj fails the verification
def _clear_diffproj_caches():
    from reference import solvers

    for fn in (diffproj.basis.make_basis, diffproj.qp.qp_matrices, diffproj.projection.problem._matrices,
               diffproj.projection._split_projection, solvers._diffproj_fn, solvers._residual_fn):
        fn.cache_clear()
    jax.clear_caches()


# a slow car ahead in the ego's lane; both inputs drive into it, and 300 ADMM iterations make
# both answers feasible (judged), passing it in the next lane. ax = 0.5 m/s^2 at t = 0, so a
# wrong xdd(0) row shows in the boundary defect.
BROKEN = SceneSpec(name="slow-car-ahead", scene=make_scene(lanes=(-3.0, 7.0), ego=(12.0, 0.0, 0.5, 0.0),
                                                           obstacles=[(25.0, 0.0, 8.0, 0.0)]),
                   behaviour=np.array([[12.0] * 4 + [0.0, 2.0, 4.0, 4.0], [16.0] * 4 + [0.0, 0.0, 4.0, 4.0]]),
                   v_des_given=False)


def _break(monkeypatch, what: str) -> None:
    if what == "basis":  # velocities 20 % short: a wrong derivative scale
        real = diffproj.basis.bernstein_matrices

        def wrong(degree, s):
            b0, b1, b2 = real(degree, s)
            return b0, 0.8 * b1, b2

        monkeypatch.setattr(diffproj.basis, "bernstein_matrices", wrong)
    elif what == "prediction":  # vy read in place of vx: every car predicted at a standstill here
        def wrong(obstacles, t):
            return obstacles[:, 0:1] + obstacles[:, 3:4] * t[None, :], obstacles[:, 1:2] + obstacles[:, 3:4] * t[None, :]

        monkeypatch.setattr(diffproj.projection.problem, "predict_obstacles", wrong)
    elif what == "equality":  # xdd pinned at the second sample instead of t = 0
        real = diffproj.qp._axis_equalities

        def wrong(basis, cfg, axis):
            rows = real(basis, cfg, axis)
            return np.concatenate([rows[:2], basis.Wdd[1][None], rows[3:]]) if axis == "x" else rows

        monkeypatch.setattr(diffproj.qp, "_axis_equalities", wrong)


def _answers() -> tuple[np.ndarray, np.ndarray]:
    """(anchors, ADMM answers) of BROKEN's inputs by diffproj as it is now (float64)."""
    from reference.solvers import diffproj_solver

    with jax.enable_x64(True):
        xs = np.asarray(jax.vmap(lambda p: BehaviouralQP().solve(p, jnp.asarray(BROKEN.scene.ego)))(
            jnp.asarray(BROKEN.behaviour)))
        xi, _ = diffproj_solver(xs, BROKEN.scene, ITERATIONS, CFG.updated(iterations=ITERATIONS))
    return xs, np.asarray(xi)


def _qp_distances(xs) -> list[float]:
    from reference.qp_independent import solve_qp_independent

    return [float(np.max(np.abs(x - solve_qp_independent(p, BROKEN.scene.ego).xi)) / max(1.0, np.max(np.abs(x))))
            for x, p in zip(xs, BROKEN.behaviour)]


def _compare(store) -> tuple[dict, dict]:
    from reference.solvers import diffproj_solver

    with jax.enable_x64(True):
        rec = compare_scene(BROKEN, iterations=ITERATIONS, dtype="float64", samples=2, seed=0,
                            solver=diffproj_solver, store=store, tables=("solver",))
    return rec, summarise({BROKEN.name: rec})


@pytest.fixture(scope="module")
def unbroken():
    """diffproj as it is on BROKEN: (anchors, answers, store, compare record, summary)."""
    _clear_diffproj_caches()
    xs, xi = _answers()
    store = ReferenceStore()
    rec, summary = _compare(store)
    return xs, xi, store, rec, summary


def test_the_unbroken_diffproj_passes_the_judge(unbroken):
    """The control: both answers feasible and on the boundary rows by the judge, the QP equal
    to its independent definition, both samples with a reference."""
    xs, xi, _, rec, summary = unbroken
    assert all(J.judge(x, BROKEN.scene, CFG).feasible for x in xi)
    assert max(_qp_distances(xs)) <= TOL.QP_INDEPENDENT_AGREEMENT
    assert not rec["failures"] and summary["solver_table"]["converged"] == 2
    assert summary["references"]["with_reference"] == 2


@pytest.mark.parametrize("what", ["basis", "prediction", "equality"])
def test_a_broken_diffproj_fails_the_verification(monkeypatch, unbroken, what):
    """Each breakage fails the verification's checks where the unbroken control passes them:
    the judge (answers infeasible or off the boundary rows) and, for the basis and the boundary
    rows, the independent QP. The broken prediction is shown through compare itself (its
    anchors, hence its references, are unchanged): the run fails, the references do not move."""
    xs0, _, store, rec0, good = unbroken
    _break(monkeypatch, what)
    _clear_diffproj_caches()
    try:
        xs, xi = _answers()
        verdicts = [J.judge(x, BROKEN.scene, CFG) for x in xi]
        qp = _qp_distances(xs)
        if what == "prediction":
            rec, bad = _compare(store)
    finally:
        monkeypatch.undo()
        _clear_diffproj_caches()
    if what == "basis":  # xd(0) off by 25 % in every answer; the QP is wrong
        assert all(v.equality > 1e-2 and not v.feasible for v in verdicts)
        assert min(qp) > 1e-2
    elif what == "equality":  # xdd(0) != ax = 0.5 in every answer; the QP is wrong
        assert all(v.equality > TOL.JUDGE_EQUALITY["float64"] and not v.feasible for v in verdicts)
        assert min(qp) > TOL.QP_INDEPENDENT_AGREEMENT
    else:  # the slow car is hit: a collision the solver did not see
        np.testing.assert_array_equal(xs, xs0)
        assert all(v.groups["obstacle"] > TOL.JUDGE_VIOLATION["float64"] for v in verdicts)
        assert bad["failing"] and bad["solver_table"]["converged"] == 0 < good["solver_table"]["converged"]
        assert [s["reference_objective"] for s in rec["samples"]] == [s["reference_objective"] for s in rec0["samples"]]


# ---------------------------------------------------------------- the Hypothesis profile follows the marker
def test_hypothesis_profile_follows_the_marker_expression():
    from tests.conftest import hypothesis_profile

    assert hypothesis_profile("not slow and not verification", {}) == "ci"  # the default run (pyproject)
    assert hypothesis_profile("", {}) == "ci"
    assert hypothesis_profile("verification", {}) == "verification"
    assert hypothesis_profile("slow", {}) == "verification"
    assert hypothesis_profile("verification or not verification", {}) == "verification"
    assert hypothesis_profile("verification", {"HYPOTHESIS_PROFILE": "dev"}) == "dev"  # the variable still wins


@pytest.mark.verification
def test_the_verification_run_loads_the_verification_profile():
    """Run by ``pytest -m verification`` (and by the check below): 2000 examples per property."""
    from hypothesis import settings

    from verify.strategies import examples

    assert settings.default.max_examples == 2000 and examples(25) == 2000


def test_pytest_m_verification_runs_the_verification_profile(tmp_path):
    import os
    import subprocess
    import sys
    from pathlib import Path

    env = {k: v for k, v in os.environ.items() if k != "HYPOTHESIS_PROFILE"}
    root = Path(__file__).resolve().parent.parent
    out = subprocess.run([sys.executable, "-m", "pytest", "-q", "-n", "0", "-p", "no:cacheprovider", "-m", "verification",
                          f"{Path(__file__).name}::test_the_verification_run_loads_the_verification_profile"],
                         cwd=root / "tests", env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0 and "1 passed" in out.stdout, out.stdout + out.stderr
