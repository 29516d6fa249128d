"""Per (planner, lanes, density) metrics from episode records.

collision rate = collided episodes / episodes; off-road rate likewise. Mean speed is the mean
over collision-free episodes of each episode's mean speed (crashed episodes are left out,
not counted as 0), with its standard deviation. Planning time is over all planning steps
(the first step of an episode includes compilation only for the first episode of a planner).
"""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from ..io import atomic_write_json, atomic_write_text

COLUMNS = ("planner", "lanes", "density", "episodes", "collisions", "collision_rate", "off_road_rate",
           "mean_speed", "speed_std", "speed_episodes", "plan_ms_median", "plan_ms_p95", "plan_failures",
           "clipped_commands", "seeds")


def outcome_stats(rs: list[dict[str, Any]]) -> dict[str, Any]:
    """Collision / off-road counts and collision-free speed of one group of episode records
    (the one definition used by the summary and by ``report``'s Fig. 5)."""
    safe = [float(r["mean_speed"]) for r in rs if not r["collided"]]
    return {
        "episodes": len(rs),
        "collisions": sum(bool(r["collided"]) for r in rs),
        "off_road_episodes": sum(bool(r.get("off_road", False)) for r in rs),
        "mean_speed": float(np.mean(safe)) if safe else None,
        "speed_std": float(np.std(safe)) if safe else None,
        "speed_episodes": len(safe),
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
            "off_road_rate": stats["off_road_episodes"] / len(rs),
            "mean_speed": stats["mean_speed"],
            "speed_std": stats["speed_std"],
            "speed_episodes": stats["speed_episodes"],
            "plan_ms_median": float(np.median(times)) if times.size else None,
            "plan_ms_p95": float(np.percentile(times, 95)) if times.size else None,
            "plan_failures": sum(int(r.get("plan_failures", 0)) for r in rs),
            "clipped_commands": sum(int(r.get("clipped_commands", 0)) for r in rs),
            "seeds": f"{seeds[0]}-{seeds[-1]}" if seeds else "",
        })
    return rows


def format_table(rows: list[dict[str, Any]]) -> str:
    head = (f"{'planner':16s} {'lanes':>5s} {'density':>7s} {'eps':>4s} {'collision':>9s} {'off-road':>8s} "
            f"{'speed m/s':>13s} {'plan ms med':>11s} {'p95':>7s} {'seeds':>9s}")
    lines = [head]
    for r in rows:
        speed = "-" if r["mean_speed"] is None else f"{r['mean_speed']:5.2f} +- {r['speed_std']:4.2f}"
        med = "-" if r["plan_ms_median"] is None else f"{r['plan_ms_median']:.1f}"
        p95 = "-" if r["plan_ms_p95"] is None else f"{r['plan_ms_p95']:.1f}"
        lines.append(f"{r['planner']:16s} {r['lanes']:5d} {r['density']:7.2f} {r['episodes']:4d} "
                     f"{100 * r['collision_rate']:8.1f}% {100 * r['off_road_rate']:7.1f}% {speed:>13s} "
                     f"{med:>11s} {p95:>7s} {r['seeds']:>9s}")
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
