"""The planning step's and the learned planners' goals, judged on the stored records.

The records are those of docs/driving (``sh docs/driving/full_table.sh``) and the convergence
measurement docs/figures/learned_convergence.json (``python docs/learned_convergence.py``). A goal
that is met is asserted; a goal not met is a strict xfail beside a floor at the level reached,
with its margin stated, so that a regression fails and a fix turns the xfail into an XPASS.
"""

import json
from pathlib import Path

import pytest

from diffproj.bench.records import read_records
from diffproj.bench.report import paired_rows
from diffproj.bench.summary import summarise

DOCS = Path(__file__).resolve().parent.parent / "docs"
DENSITIES = (1.5, 2.5, 3.0)


def _cells(lanes: int, directory: str | None = None) -> dict:
    rows = summarise(read_records(DOCS / "driving" / (directory or f"cpu-{lanes}-lane") / "episodes.jsonl"))
    return {(r["planner"], r["density"]): r for r in rows}


ROADS = {lanes: _cells(lanes) for lanes in (4, 2)}


def _speed_ratios(planner: str, reference: str) -> dict:
    return {(lanes, d): ROADS[lanes][(planner, d)]["mean_speed"] / ROADS[lanes][(reference, d)]["mean_speed"]
            for lanes in ROADS for d in DENSITIES}


@pytest.mark.parametrize("planner", ["grid", "batch"])
def test_the_safe_step_collides_in_at_most_2_of_50_and_never_drives_a_known_collision(planner):
    for lanes, cells in ROADS.items():
        for d in DENSITIES:
            r = cells[(planner, d)]
            assert r["episodes"] == 50 and r["collisions"] <= 2, (lanes, d)
            assert r["driven_infeasible_with_feasible_sample"] <= 0.01 * r["planned_steps"], (lanes, d)


def test_the_safe_step_grid_and_batch_as_fast_as_idm_everywhere():
    """Met: grid >= 1.06 x IDM's collision-free mean speed in every cell, Batch-MPC >= 1.02 (the
    closest: two lanes at 3.0, 3.10 against 3.02 m/s, with intervals that overlap)."""
    for planner in ("grid", "batch"):
        assert min(_speed_ratios(planner, "idm").values()) >= 1.0, planner


def _convergence():
    summary = json.loads((DOCS / "figures" / "learned_convergence.json").read_text())["summary"]
    return {name: summary[name]["restarts/50"] for name in ("grid", "supervised", "self-supervised")}


def test_the_self_supervised_sampler_meets_the_convergence_goal():
    """At the planners' 50 iterations with restarts, on the 88 held-out scenes: at least the
    grid's scenes covered and a higher share of feasible samples (reached: 86 of 86, 77.5 %
    against 46.0 %)."""
    c = _convergence()
    assert c["self-supervised"]["covered_scenes"] >= c["grid"]["covered_scenes"]
    assert c["self-supervised"]["share"] > c["grid"]["share"]


def test_the_supervised_sampler_convergence_floor():
    """Reached: 84 scenes against the grid's 86, 78.8 % of samples feasible against 46.0 %.
    Floor: within 4 scenes of the grid (2 of margin) and a higher share."""
    c = _convergence()
    assert c["supervised"]["covered_scenes"] >= c["grid"]["covered_scenes"] - 4
    assert c["supervised"]["share"] > c["grid"]["share"]


@pytest.mark.xfail(strict=True, raises=AssertionError, reason="the CVAE alone (the default sampler) covers 84 scenes, the grid 86")
def test_the_supervised_sampler_convergence_goal():
    c = _convergence()
    assert c["supervised"]["covered_scenes"] >= c["grid"]["covered_scenes"]


def test_the_mixed_samplers_meet_the_convergence_goal():
    """With a tenth of the batch from the grid (``--grid-share 0.1``, docs/learning/grid_share.sh)
    both learned samplers meet the goal against the default run's grid (reached: CVAE 86 scenes and
    75.9 %, MLP 86 and 74.4 %, grid 86 and 46.0 %), and against the mixed run's own grid (the
    AVX2 host's: 86 scenes, 10,121 feasible samples of 22,000 against the default run's 10,124 on
    the AVX-512 host; the two hosts' grids are held to the same scenes and to 5e-4 in share,
    about three times the difference measured)."""
    path = DOCS / "learning" / "grid-share" / "convergence.json"
    stored = json.loads(path.read_text())
    assert stored["settings"]["grid_share"] == 0.1 and len(stored["scenes"]) == 88
    mixed = {name: stored["summary"][name]["restarts/50"] for name in ("grid", "supervised", "self-supervised")}
    c = _convergence()
    assert mixed["grid"]["covered_scenes"] == c["grid"]["covered_scenes"]
    assert abs(mixed["grid"]["share"] - c["grid"]["share"]) <= 5e-4
    for grid in (c["grid"], mixed["grid"]):
        for name in ("supervised", "self-supervised"):
            assert mixed[name]["covered_scenes"] >= grid["covered_scenes"], name
            assert mixed[name]["share"] > grid["share"], name


def test_the_shifted_samplers_meet_the_convergence_goal():
    """With the shared shifts (``--shift-std 5,4``, docs/learning/spread), at 50 iterations with
    restarts on the 88 scenes: each learned sampler covers at least the grid's scenes with a
    higher share of feasible samples (reached: the CVAE 86 of 86 at 64.3 %, the MLP 86 at 77.5 %,
    grid 46.0 %)."""
    for name, file in (("supervised", "convergence-shift-cvae.json"), ("self-supervised", "convergence-shift.json")):
        summary = json.loads((DOCS / "learning" / "spread" / file).read_text())["summary"]
        mine, grid = summary[name]["restarts/50"], summary["grid"]["restarts/50"]
        assert mine["covered_scenes"] >= grid["covered_scenes"], name
        assert mine["share"] > grid["share"], name


def test_the_self_supervised_speed_floor_against_grid():
    """Reached: 0.71-0.87 x grid's mean speed (the lowest: four lanes at 3.0, 5.90 against 8.29
    m/s). Floor: 0.64 (7 points of margin: the relative half-width of that cell's speed interval,
    0.43 / 5.90); and in no cell more than 2 collisions above grid's."""
    ratios = _speed_ratios("self-supervised", "grid")
    assert min(ratios.values()) >= 0.64
    for lanes, cells in ROADS.items():
        for d in DENSITIES:
            assert cells[("self-supervised", d)]["collisions"] <= cells[("grid", d)]["collisions"] + 2


@pytest.mark.xfail(strict=True, raises=AssertionError,
                   reason="the self-supervised planner is 0.56-2.52 m/s slower than grid in every cell")
def test_the_self_supervised_goal_at_least_as_fast_as_grid_everywhere():
    assert min(_speed_ratios("self-supervised", "grid").values()) >= 1.0


def _shifted_ratios() -> dict:
    """(lanes, density) -> the shifted self-supervised planner's collision-free mean speed over
    grid's, both driven on one host and seeds (docs/learning/spread.sh), and its collisions
    minus grid's."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("driving_tables", DOCS / "driving_tables.py")
    tables = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tables)
    out = {}
    for lanes in (4, 2):
        mine = {r["density"]: r for r in summarise(read_records(
            tables.SPREAD / f"self-supervised-shift-{lanes}-lane" / "episodes.jsonl"))}
        grid = {r["density"]: r for r in summarise(tables._spread_grid(lanes))}
        for d in DENSITIES:
            out[(lanes, d)] = (mine[d]["mean_speed"] / grid[d]["mean_speed"], mine[d]["collisions"] - grid[d]["collisions"])
    return out


def test_the_shifted_self_supervised_speed_floor_against_grid():
    """With the shared shifts (``--shift-std 5,4``), reached: 0.94-1.002 x grid's mean speed (the
    lowest: four lanes at 3.0, 7.85 against 8.32 m/s). Floor: 0.85 (9 points of margin: the
    relative half-width of that cell's speed interval, 0.70 / 7.85), and in no cell more than 2
    collisions above grid's."""
    cells = _shifted_ratios()
    assert min(ratio for ratio, _ in cells.values()) >= 0.85
    assert max(extra for _, extra in cells.values()) <= 2


@pytest.mark.xfail(strict=True, raises=AssertionError,
                   reason="with the shared shifts the self-supervised planner reaches grid's speed in 1 of 6 cells")
def test_the_shifted_self_supervised_goal_at_least_as_fast_as_grid_everywhere():
    assert min(ratio for ratio, _ in _shifted_ratios().values()) >= 1.0


def _dense_pairs(lanes: int):
    records = [r for name in (f"cpu-{lanes}-lane", f"cpu-{lanes}-lane-extra")
               for r in read_records(DOCS / "driving" / name / "episodes.jsonl") if r["density"] == 3.0]
    grid = [r for r in records if r["planner"] == "grid"]
    return {name: paired_rows([r for r in records if r["planner"] == name], grid)[0]
            for name in ("supervised", "self-supervised")}


def _better_than_grid(p: dict) -> bool:
    low, high = p["speed_diff_ci"]
    fewer = p["only_a"] < p["only_b"] and p["mcnemar_exact_p"] < 0.05
    faster = low is not None and low > 0
    worse = p["only_a"] > p["only_b"] and p["mcnemar_exact_p"] < 0.05 or (high is not None and high < 0)
    return (fewer or faster) and not worse


def test_the_learned_planners_at_density_3_floor():
    """100 paired episodes per road at 3.0: neither learned planner collides more often than
    grid with p < 0.05 (reached: 0 collisions each, grid 0), and each stays within 2.5 m/s of
    grid (reached: at most 2.14 m/s slower, four lanes, the MLP)."""
    for lanes in (4, 2):
        for name, p in _dense_pairs(lanes).items():
            assert p["paired_episodes"] == 100, (lanes, name)
            assert not (p["only_a"] > p["only_b"] and p["mcnemar_exact_p"] < 0.05), (lanes, name)
            assert p["speed_diff_mean"] >= -2.5, (lanes, name)


@pytest.mark.xfail(strict=True, raises=AssertionError,
                   reason="at 3.0 no learned planner is better than grid: no collisions on either side, all slower")
def test_the_learned_planners_goal_better_than_grid_at_density_3():
    for lanes in (4, 2):
        assert any(_better_than_grid(p) for p in _dense_pairs(lanes).values()), lanes
