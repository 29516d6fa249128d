"""``diffproj report --collisions DIR``: what preceded every collision of a bench run.

For each collided episode it prints the last 2 s step by step (``sim.forensic``): the choice,
the driven plan's residual and the batch's best, the number of feasible samples, the kind of
the chosen sample, the start's infeasibility, the plan's first predicted contact, the tracking
error and the hit car's prediction error. Records written before the trace existed still get
the steps their per-step lists allow (residual, choice, infeasible start).

It also counts, over every planning step of the run, how many drove a plan whose residual
exceeds the feasible residual, and how many of those did so outside an infeasible start while
the batch held a feasible sample: the planning step should make that count zero.

Written next to the records: ``collisions.json`` and ``collisions.txt``.
"""

from __future__ import annotations

import collections
from pathlib import Path
from typing import Any

from ..io import atomic_write_json, atomic_write_text
from ..sim.forensic import WINDOW_S, collision_rows
from .summary import FEASIBLE_RESIDUAL, driven_steps



def _coarse_rows(record: dict[str, Any]) -> dict[str, Any]:
    """A forensic from the per-step lists alone (records without a ``forensic`` trace)."""
    k = int(record["collision_step"])
    dt = float(record["sim_time_s"]) / max(1, int(record["steps"]))
    first = max(0, k - int(round(WINDOW_S / dt)) + 1)
    infeasible = {int(e["step"]) for e in record.get("infeasible_steps", [])}
    residual, choice = record.get("residual", []), record.get("choice", [])
    feasible = record.get("feasible_samples") or [None] * len(residual)
    entries = [{"step": i, "t": round(i * dt, 3), "choice": choice[i] if i < len(choice) else None,
                "reasons": ["infeasible start"] if i in infeasible else [],
                "ego": None, "neighbours": [], "residual": residual[i] if i < len(residual) else None,
                "feasible": feasible[i] if i < len(feasible) else None}
               for i in range(first, k + 1)]
    out = collision_rows(record | {"forensic": entries}, FEASIBLE_RESIDUAL)
    out["summary"]["trace"] = "coarse"
    return out


def step_counts(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (planner, lanes, density): ``summary.driven_steps`` of its records."""
    cells: dict[tuple, list[dict[str, Any]]] = {}
    for r in records:
        cells.setdefault((r["planner"], int(r["lanes"]), float(r["density"])), []).append(r)
    return [{"planner": p, "lanes": l, "density": d, "episodes": len(rs)} | driven_steps(rs)
            for (p, l, d), rs in sorted(cells.items())]


def _fmt(value, spec: str = "") -> str:
    if value is None:
        return "-"
    return format(value, spec) if spec else str(value)


def format_collisions(forensics: list[dict[str, Any]], counts: list[dict[str, Any]]) -> str:
    lines = ["Planning steps that drove a plan with residual > "
             f"{FEASIBLE_RESIDUAL} m (all / outside infeasible starts / while a feasible sample existed):"]
    for c in counts:
        steps, driven = c["planned_steps"], c["driven_infeasible_steps"]
        share = 100.0 * driven / steps if steps else 0.0
        lines.append(f"  {c['planner']:16s} lanes={c['lanes']} d={c['density']:.2f}: {steps} steps, "
                     f"{driven} ({share:.1f} %) / {c['driven_infeasible_outside_starts']} / "
                     f"{_fmt(c['driven_infeasible_with_feasible_sample'])}")
    by_category = collections.Counter((f["summary"]["planner"], f["summary"]["category"]) for f in forensics)
    lines.append("")
    lines.append(f"Collisions: {len(forensics)}; what preceded them (last {WINDOW_S:g} s):")
    for (planner, category), n in sorted(by_category.items()):
        lines.append(f"  {planner:16s} {category:48s} {n}")
    for f in forensics:
        s = f["summary"]
        lines.append("")
        lines.append(f"{s['planner']} lanes={s['lanes']} d={s['density']} seed={s['seed']} step={s['step']} "
                     f"cause={s['cause']} other={_fmt(s['other_id'])} (speed {_fmt(s['other_speed'], '.2f')} m/s) "
                     f"ego speed {_fmt(s['ego_speed'], '.2f')} m/s -> {s['category']}")
        lines.append(f"  {'step':>4s} {'choice':7s} {'residual':>9s} {'best':>9s} {'feasible':>8s} {'kind':8s} "
                     f"{'contact s':>9s} {'r 2s':>5s} {'track m':>7s} {'pred m':>6s}  start")
        for r in f["steps"]:
            lines.append(f"  {r['step']:4d} {_fmt(r['choice']):7s} {_fmt(r['residual'], '9.4f'):>9s} "
                         f"{_fmt(r['best_residual'], '9.4f'):>9s} {_fmt(r['feasible']):>8s} {_fmt(r['kind']):8s} "
                         f"{_fmt(r['plan_first_contact_s'], '.2f'):>9s} {_fmt(r['plan_min_radius_2s'], '.2f'):>5s} "
                         f"{_fmt(r['tracking_error'], '.3f'):>7s} {_fmt(r['other_prediction_error'], '.2f'):>6s}  "
                         f"{r['reasons']}")
    return "\n".join(lines)


def collision_report(records: list[dict[str, Any]], out: str | Path) -> tuple[list[Path], str]:
    """The forensic of every collision in ``records``: ``collisions.{json,txt}`` in ``out``."""
    forensics = []
    for r in records:
        if not r.get("collided") or r.get("collision_step") is None:
            continue
        f = collision_rows(r, FEASIBLE_RESIDUAL) if r.get("forensic") else _coarse_rows(r)
        forensics.append(f)
    counts = step_counts(records)
    text = format_collisions(forensics, counts)
    out = Path(out)
    paths = [out / "collisions.json", out / "collisions.txt"]
    atomic_write_json(paths[0], {"feasible_residual_m": FEASIBLE_RESIDUAL, "window_s": WINDOW_S,
                                 "step_counts": counts, "collisions": forensics})
    atomic_write_text(paths[1], text + "\n")
    return paths, text
