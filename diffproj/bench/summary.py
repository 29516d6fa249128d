"""Per (planner, lanes, density) metrics from episode records, with 95 % intervals.

collision rate = collided episodes / episodes; off-road rate likewise; each rate comes with
its count and a Wilson 95 % interval (``scipy.stats.binomtest(k, n).proportion_ci(method=
'wilson')``). Mean speed is the mean over collision-free episodes of each episode's mean speed
(crashed episodes are left out, not counted as 0), with its standard deviation and a 95 %
Student-t interval (mean +- t_0.975(m - 1) sd / sqrt(m), sd with ddof = 1; none for m < 2).
Collisions are also counted by cause (``sim.collisions.CAUSES``). Planning time is over all
planning steps (the first step of an episode includes compilation only for the first
episode of a planner).
"""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from ..io import atomic_write_json, atomic_write_text
from ..sim.collisions import CAUSES

CONFIDENCE = 0.95
COLUMNS = ("planner", "lanes", "density", "episodes", "collisions", "collision_rate", "collision_ci_low",
           "collision_ci_high", "off_road_episodes", "off_road_rate", "off_road_ci_low", "off_road_ci_high",
           "mean_speed", "speed_std", "speed_ci_low", "speed_ci_high", "speed_episodes",
           *(f"cause_{c}" for c in CAUSES), "cause_unknown",
           "traffic_crashes_without_ego_mean", "infeasible_start_steps_mean", "overlap_start_steps_mean",
           "brake_fallback_steps_mean", "collisions_after_infeasible_start", "collisions_after_brake",
           "planned_steps", "driven_infeasible_steps", "driven_infeasible_outside_starts",
           "driven_infeasible_with_feasible_sample",
           "plan_ms_median", "plan_ms_p95", "plan_failures", "clipped_commands", "seeds")

#: m: a plan with a larger residual is known to violate a constraint (SelectionConfig.feasible_residual)
FEASIBLE_RESIDUAL = 0.01


def driven_steps(rs: Iterable[dict[str, Any]]) -> dict[str, int | None]:
    """Planning steps of a group of records, the steps that drove a plan with residual above
    ``FEASIBLE_RESIDUAL``, those outside infeasible starts, and those of them at which the batch
    held a feasible sample (None when a record does not say: a planner without a batch of
    samples, such as MPPI, or a record made before it was recorded)."""
    out: dict[str, Any] = {"planned_steps": 0, "driven_infeasible_steps": 0, "driven_infeasible_outside_starts": 0,
                           "driven_infeasible_with_feasible_sample": 0}
    known = True
    for r in rs:
        infeasible = {int(e["step"]) for e in r.get("infeasible_steps", [])}
        feasible = r.get("feasible_samples")
        known = known and feasible is not None
        for i, (res, choice) in enumerate(zip(r.get("residual", []), r.get("choice", []))):
            if choice == "self":
                continue
            out["planned_steps"] += 1
            if choice != "plan" or res is None or res <= FEASIBLE_RESIDUAL:
                continue
            out["driven_infeasible_steps"] += 1
            if i in infeasible:
                continue
            out["driven_infeasible_outside_starts"] += 1
            if feasible is None or i >= len(feasible) or feasible[i] is None:
                known = False  # a planner without a batch of samples (MPPI) does not say
            elif feasible[i] > 0:
                out["driven_infeasible_with_feasible_sample"] += 1
    if not known:
        out["driven_infeasible_with_feasible_sample"] = None
    return out


def wilson_interval(k: int, n: int, confidence: float = CONFIDENCE) -> tuple[float, float] | tuple[None, None]:
    """Wilson score interval (low, high) for k successes in n trials; (None, None) for n = 0."""
    if n <= 0:
        return None, None
    from scipy.stats import binomtest

    ci = binomtest(int(k), int(n)).proportion_ci(confidence_level=confidence, method="wilson")
    return float(ci.low), float(ci.high)


def mean_interval(values, confidence: float = CONFIDENCE) -> tuple[float | None, float | None, float | None]:
    """(mean, low, high): Student-t interval of the mean (None bounds for fewer than 2 values)."""
    v = np.asarray(list(values), dtype=float)
    if v.size == 0:
        return None, None, None
    mean = float(v.mean())
    if v.size < 2:
        return mean, None, None
    from scipy.stats import t

    half = float(t.ppf(0.5 + 0.5 * confidence, v.size - 1) * v.std(ddof=1) / np.sqrt(v.size))
    return mean, mean - half, mean + half


def _mean(rs, key) -> float | None:
    values = [float(r[key]) for r in rs if isinstance(r.get(key), (int, float))]
    return float(np.mean(values)) if values else None


def outcome_stats(rs: list[dict[str, Any]]) -> dict[str, Any]:
    """Collision / off-road counts with Wilson intervals, collision causes, and collision-free
    speed with its t-interval, of one group of episode records (the one definition used by the
    summary and by ``report``'s Fig. 5)."""
    n = len(rs)
    safe = [float(r["mean_speed"]) for r in rs if not r["collided"]]
    collisions = sum(bool(r["collided"]) for r in rs)
    off_road = sum(bool(r.get("off_road", False)) for r in rs)
    mean, low, high = mean_interval(safe)
    causes = {c: 0 for c in CAUSES} | {"unknown": 0}
    for r in rs:
        if r["collided"]:
            cause = r.get("collision_cause")
            causes[cause if cause in causes else "unknown"] += 1
    return {
        "episodes": n,
        "collisions": collisions,
        "collision_ci": wilson_interval(collisions, n),
        "off_road_episodes": off_road,
        "off_road_ci": wilson_interval(off_road, n),
        "mean_speed": mean,
        "speed_std": float(np.std(safe)) if safe else None,
        "speed_ci": (low, high),
        "speed_episodes": len(safe),
        "causes": causes,
        "traffic_crashes_without_ego_mean": _mean(rs, "traffic_crashes_without_ego"),
        "infeasible_start_steps_mean": _mean(rs, "infeasible_start_steps"),
        "overlap_start_steps_mean": _mean(rs, "overlap_start_steps"),
        "brake_fallback_steps_mean": _mean(rs, "brake_fallback_steps"),
        "collisions_after_infeasible_start": sum(bool(r.get("collision_after_infeasible_start")) for r in rs),
        "collisions_after_brake": sum(bool(r.get("collision_after_brake")) for r in rs),
    }


def summarise(records: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    groups: dict[tuple, list[dict[str, Any]]] = {}
    for r in records:
        groups.setdefault((r["planner"], int(r["lanes"]), float(r["density"])), []).append(r)
    rows = []
    for (planner, lanes, density), rs in sorted(groups.items()):
        stats = outcome_stats(rs)
        times = np.concatenate([np.asarray(r["timing"]["plan_ms"], dtype=float) for r in rs]) if rs else np.zeros(0)
        seeds = sorted(int(r["seed"]) for r in rs)
        rows.append({
            "planner": planner, "lanes": lanes, "density": density, "episodes": len(rs),
            "collisions": stats["collisions"],
            "collision_rate": stats["collisions"] / len(rs),
            "collision_ci_low": stats["collision_ci"][0], "collision_ci_high": stats["collision_ci"][1],
            "off_road_episodes": stats["off_road_episodes"],
            "off_road_rate": stats["off_road_episodes"] / len(rs),
            "off_road_ci_low": stats["off_road_ci"][0], "off_road_ci_high": stats["off_road_ci"][1],
            "mean_speed": stats["mean_speed"],
            "speed_std": stats["speed_std"],
            "speed_ci_low": stats["speed_ci"][0], "speed_ci_high": stats["speed_ci"][1],
            "speed_episodes": stats["speed_episodes"],
            **{f"cause_{c}": k for c, k in stats["causes"].items()},
            **{k: stats[k] for k in ("traffic_crashes_without_ego_mean", "infeasible_start_steps_mean",
                                     "overlap_start_steps_mean", "brake_fallback_steps_mean",
                                     "collisions_after_infeasible_start", "collisions_after_brake")},
            **driven_steps(rs),
            "plan_ms_median": float(np.median(times)) if times.size else None,
            "plan_ms_p95": float(np.percentile(times, 95)) if times.size else None,
            "plan_failures": sum(int(r.get("plan_failures", 0)) for r in rs),
            "clipped_commands": sum(int(r.get("clipped_commands", 0)) for r in rs),
            "seeds": f"{seeds[0]}-{seeds[-1]}" if seeds else "",
        })
    return rows


def format_rate(k: int, n: int, low: float | None, high: float | None) -> str:
    """'k/n p % [low, high]' with the interval in %."""
    if not n:
        return "-"
    return f"{k}/{n} {100 * k / n:.0f}% [{100 * low:.0f}, {100 * high:.0f}]"


def format_speed(mean: float | None, low: float | None, high: float | None, m: int) -> str:
    if mean is None:
        return "- (0)"
    if low is None:
        return f"{mean:.2f} ({m})"
    return f"{mean:.2f} [{low:.2f}, {high:.2f}] ({m})"


def format_causes(row: dict[str, Any]) -> str:
    short = {"rear_ended_by_traffic": "rear", "ego_into_car_ahead": "ahead", "side_ego_lane_change": "side-ego",
             "side_other_lane_change": "side-other", "into_crashed_or_stopped": "stopped", "unknown": "?"}
    parts = [f"{label} {row[f'cause_{c}']}" for c, label in short.items() if row.get(f"cause_{c}")]
    return ", ".join(parts) or "-"


def format_table(rows: list[dict[str, Any]]) -> str:
    """Plain-text table: rates as count/episodes, % and Wilson 95 % interval; speed as the
    collision-free mean with its 95 % t-interval and the number of those episodes."""
    head = (f"{'planner':16s} {'lanes':>5s} {'density':>7s} {'collision [95% CI]':>22s} {'off-road [95% CI]':>22s} "
            f"{'speed m/s [95% CI] (n)':>26s} {'drove c_res>0.01':>16s} {'plan ms med':>11s} {'p95':>7s} "
            f"{'seeds':>7s}  causes")
    lines = [head]
    for r in rows:
        med = "-" if r["plan_ms_median"] is None else f"{r['plan_ms_median']:.1f}"
        p95 = "-" if r["plan_ms_p95"] is None else f"{r['plan_ms_p95']:.1f}"
        collision = format_rate(r["collisions"], r["episodes"], r["collision_ci_low"], r["collision_ci_high"])
        off_road = format_rate(r["off_road_episodes"], r["episodes"], r["off_road_ci_low"], r["off_road_ci_high"])
        speed = format_speed(r["mean_speed"], r["speed_ci_low"], r["speed_ci_high"], r["speed_episodes"])
        steps = r.get("planned_steps") or 0
        drove = f"{100.0 * r['driven_infeasible_steps'] / steps:.1f}%" if steps else "-"
        lines.append(f"{r['planner']:16s} {r['lanes']:5d} {r['density']:7.2f} {collision:>22s} {off_road:>22s} "
                     f"{speed:>26s} {drove:>16s} {med:>11s} {p95:>7s} {r['seeds']:>7s}  {format_causes(r)}")
    return "\n".join(lines)


def write_summary(out: str | Path, rows: list[dict[str, Any]]) -> None:
    out = Path(out)
    atomic_write_json(out / "summary.json", rows)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=COLUMNS)
    writer.writeheader()
    for r in rows:
        writer.writerow({k: ("" if r[k] is None else r[k]) for k in COLUMNS})
    atomic_write_text(out / "summary.csv", buf.getvalue())
    atomic_write_text(out / "summary.txt", format_table(rows) + "\n")
