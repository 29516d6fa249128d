"""Intervals on every rate and speed (summary, Fig. 5) and the paired comparison of two runs."""

from __future__ import annotations

import json

import pytest

from diffproj.bench.report import make_report, paired_rows
from diffproj.bench.summary import format_table, mean_interval, summarise, wilson_interval, write_summary


def _rec(planner, seed, collided, speed=10.0, cause=None, density=2.5):
    return {"planner": planner, "lanes": 4, "density": density, "seed": seed, "preset": "cpu", "collided": collided,
            "collision_cause": cause if collided else None, "off_road": seed == 0, "mean_speed": speed,
            "steps": 3, "sim_time_s": 0.6, "speed": [speed] * 3, "timing": {"plan_ms": [1.0, 2.0, 3.0]},
            "traffic_crashes_without_ego": 1, "infeasible_start_steps": 2, "brake_fallback_steps": 1,
            "collision_after_brake": collided}


def test_wilson_and_t_intervals():
    low, high = wilson_interval(2, 10)
    assert (low, high) == pytest.approx((0.0567, 0.5098), abs=5e-4)  # textbook Wilson values
    assert wilson_interval(0, 50)[0] == 0.0 and 0.05 < wilson_interval(0, 50)[1] < 0.08
    assert wilson_interval(0, 0) == (None, None)
    mean, lo, hi = mean_interval([10.0, 12.0])
    assert mean == 11.0 and (lo, hi) == pytest.approx((11.0 - 12.706 * 1.0, 11.0 + 12.706 * 1.0), abs=1e-3)
    assert mean_interval([3.0]) == (3.0, None, None) and mean_interval([]) == (None, None, None)


def test_summary_carries_intervals_counts_and_causes(tmp_path):
    records = [_rec("grid", 0, True, 2.0, "ego_into_car_ahead"), _rec("grid", 1, True, 3.0, "side_ego_lane_change"),
               _rec("grid", 2, False, 10.0), _rec("grid", 3, False, 12.0), _rec("grid", 4, True, 1.0)]
    (row,) = summarise(records)
    assert row["collisions"] == 3 and (row["collision_ci_low"], row["collision_ci_high"]) == pytest.approx(
        wilson_interval(3, 5))
    assert row["off_road_episodes"] == 1 and row["off_road_ci_high"] == pytest.approx(wilson_interval(1, 5)[1])
    assert row["mean_speed"] == 11.0 and row["speed_ci_low"] == pytest.approx(11.0 - 12.706, abs=1e-3)
    assert row["cause_ego_into_car_ahead"] == 1 and row["cause_side_ego_lane_change"] == 1
    assert row["cause_unknown"] == 1  # an old record without a cause
    assert row["collisions_after_brake"] == 3 and row["brake_fallback_steps_mean"] == 1.0
    text = format_table([row])
    assert "3/5 60% [23, 88]" in text and "11.00 [-1.71, 23.71] (2)" in text and "ahead 1" in text
    write_summary(tmp_path, [row])
    assert "collision_ci_low" in (tmp_path / "summary.csv").read_text().splitlines()[0]


def test_fig5_json_has_the_intervals(tmp_path):
    path = tmp_path / "episodes.jsonl"
    path.write_text("".join(json.dumps(_rec("grid", i, i < 2, 10.0 + i, "ego_into_car_ahead")) + "\n" for i in range(6)))
    make_report(tmp_path)
    (group,) = json.loads((tmp_path / "fig5.json").read_text())["groups"]
    assert group["collision_ci_pct"] == pytest.approx([100 * v for v in wilson_interval(2, 6)])
    assert group["speed_ci"] == pytest.approx(list(mean_interval([12.0, 13.0, 14.0, 15.0])[1:]))
    assert group["causes"]["ego_into_car_ahead"] == 2


def test_paired_comparison_on_the_same_seeds(tmp_path, capsys):
    a = [_rec("grid", s, s < 6, 10.0 + s) for s in range(10)]
    b = [_rec("grid", s, s == 0, 9.0 + s) for s in range(12)]  # two seeds A does not have
    (row,) = paired_rows(a, b)
    assert (row["paired_episodes"], row["only_a"], row["only_b"], row["both"]) == (10, 5, 0, 1)
    assert row["unpaired_b"] == 2 and row["mcnemar_exact_p"] == pytest.approx(2 * 0.5 ** 5)
    assert row["speed_diff_mean"] == pytest.approx(1.0) and row["speed_pairs"] == 4
    for name, records in (("A", a), ("B", b)):
        (tmp_path / name).mkdir()
        (tmp_path / name / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    from diffproj.cli import main

    assert main(["report", str(tmp_path / "A"), str(tmp_path / "B")]) == 0
    out = capsys.readouterr().out
    assert "McNemar" in out and "0.0625" in out
    saved = json.loads((tmp_path / "A" / "compare.json").read_text())
    assert saved["rows"][0]["only_a"] == 5
    # different planner names pair when each run holds one
    (row,) = paired_rows(a, [dict(r, planner="mppi") for r in b])
    assert (row["a"], row["b"]) == ("grid", "mppi")
    with pytest.raises(ValueError, match="cannot pair"):
        paired_rows(a + [dict(a[0], planner="batch")], [dict(r, planner="mppi") for r in b] + [dict(b[0], planner="idm")])
