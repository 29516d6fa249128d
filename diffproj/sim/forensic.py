"""What preceded a collision: a step-by-step trace of the last seconds of an episode.

The episode runner keeps the last ``window`` planning steps in a ring buffer of plain-JSON
entries (``StepTrace.entry``) and stores them in the record of an episode that ends in a
collision (``record["forensic"]``). ``collision_rows`` turns such a record into the rows that
``diffproj report --collisions DIR`` prints.

Per step: the choice (plan, brake, failure), the chosen sample's residual and the batch's best,
how many samples were feasible (c_res <= the selection's feasible residual), the kind of the
chosen sample, the reasons the start was infeasible, the chosen plan's danger against the
predicted cars (first time inside a collision ellipse, least normalised ellipse radius over the
first 2 s), the ego's world pose, the plan's predicted position one step later, and the nearest
cars' world states. From consecutive entries it derives the tracking error (where the ego
actually was one step later, against where the plan put it) and, for the car that was hit, the
error of the constant-velocity prediction made at each step at the time of contact.
"""

from __future__ import annotations

import collections
import math
from typing import Any, Iterable

import numpy as np

from ..basis import evaluate_axes, make_basis
from ..config import PlannerConfig
from ..obstacles import predict_obstacles
from .control import plan_state

#: s: how far back the forensic reaches before a collision
WINDOW_S = 2.0
#: neighbours kept per step (nearest first)
NEIGHBOURS = 4
#: s: the horizon over which a plan's least ellipse radius is reported
NEAR_S = 2.0


def _r(value: float | None, digits: int = 4):
    if value is None or not math.isfinite(value):
        return None
    return round(float(value), digits)


def plan_danger(xi, scene, config: PlannerConfig) -> tuple[float | None, float]:
    """(first time s at which the plan ``xi`` (2n,) enters a predicted car's collision ellipse,
    or None; least normalised ellipse radius over the first ``NEAR_S`` s, < 1 is inside), for
    the cars of ``scene`` predicted as the planner predicts them."""
    basis = make_basis(config.basis)
    xi = np.asarray(xi, dtype=np.float64)
    x, y = evaluate_axes(xi, basis.W)
    obs = np.asarray(scene.obstacles, dtype=np.float64)
    mask = np.asarray(scene.mask) > 0
    if not mask.any():
        return None, math.inf
    ox, oy = predict_obstacles(obs[mask], basis.t)
    proj = config.projection
    radius = np.hypot((x[None] - ox) / proj.problem.ellipse_a, (y[None] - oy) / proj.problem.ellipse_b).min(axis=0)
    inside = np.flatnonzero(radius < 1.0)
    first = float(basis.t[inside[0]]) if inside.size else None
    near = basis.t <= NEAR_S + 1e-9
    return first, float(radius[near].min())


def _neighbours(observed) -> list[dict[str, Any]]:
    out = []
    for v in observed.neighbours[:NEIGHBOURS]:
        lane = getattr(v, "lane_index", None)
        vel = np.asarray(v.velocity, dtype=np.float64)
        out.append({"id": int(getattr(v, "diffproj_id", -1)), "x": _r(v.position[0]), "y": _r(v.position[1]),
                    "vx": _r(vel[0]), "vy": _r(vel[1]), "lane": None if lane is None else int(lane[2]),
                    "crashed": bool(v.crashed)})
    return out


class StepTrace:
    """The ring buffer of the last ``window`` planning steps of one episode."""

    def __init__(self, config: PlannerConfig, dt: float, window_s: float = WINDOW_S) -> None:
        self.config = config
        self.dt = float(dt)
        self.entries: collections.deque = collections.deque(maxlen=max(1, int(round(window_s / dt))))

    def add(self, k: int, observed, plan, choice: str, reasons: Iterable[str], speed: float) -> None:
        """Log step ``k``: ``plan`` is the planner's ``PlanOutput`` (None on failure or a planner
        that drives itself); ``choice`` what was driven."""
        entry: dict[str, Any] = {
            "step": int(k), "t": _r(k * self.dt, 3), "choice": choice,
            "reasons": [_short_reason(r) for r in reasons],
            "ego": {"x": _r(observed.ego_position[0]), "y": _r(observed.ego_position[1]), "speed": _r(speed),
                    "heading": _r(observed.ego_heading)},
            "neighbours": _neighbours(observed),
        }
        if plan is not None:
            info = plan.info or {}
            first, near = plan_danger(plan.xi, observed.scene, self.config)
            offset = plan_state(plan.xi, self.dt, self.config.basis)[0]
            entry |= {
                "residual": _r(plan.residual, 6), "best_residual": _r(info.get("best_residual"), 6),
                "feasible": info.get("feasible"), "batch": info.get("batch"), "kind": info.get("kind"),
                "plan_first_contact_s": _r(first, 3), "plan_min_radius_2s": _r(near),
                "plan_next": [_r(observed.ego_position[0] + offset[0]), _r(observed.ego_position[1] + offset[1])],
            }
        self.entries.append(entry)

    def dump(self) -> list[dict[str, Any]]:
        return list(self.entries)


def _short_reason(reason: str) -> str:
    """'obstacle 3 at (..)' -> 'obstacle 3 inside ellipse'; others: their first words."""
    words = reason.split()
    if words[:1] == ["obstacle"]:
        return f"obstacle {words[1]} inside ellipse"
    if "lane" in reason:
        return "outside lane bounds"
    if "speed" in reason:
        return "speed out of range"
    if "acceleration" in reason:
        return "acceleration above a_max"
    return reason


def _step_rows(entries: list[dict[str, Any]], collision: dict[str, Any] | None) -> list[dict[str, Any]]:
    """Per-step rows with the derived tracking and prediction errors."""
    other = None if collision is None else collision.get("other", {})
    rows = []
    for i, e in enumerate(entries):
        row = {k: e.get(k) for k in ("step", "t", "choice", "residual", "best_residual", "feasible", "batch",
                                     "kind", "plan_first_contact_s", "plan_min_radius_2s")}
        row["reasons"] = "; ".join(e.get("reasons") or []) or "-"
        nxt = entries[i + 1]["ego"] if i + 1 < len(entries) else None
        if e.get("plan_next") is not None and nxt is not None and e["choice"] == "plan":
            row["tracking_error"] = _r(math.hypot(nxt["x"] - e["plan_next"][0], nxt["y"] - e["plan_next"][1]), 3)
        else:
            row["tracking_error"] = None
        row["other_prediction_error"] = None
        if other and collision.get("time_s") is not None:
            for n in e.get("neighbours", ()):
                if n["id"] == other.get("id"):
                    lead = collision["time_s"] - e["t"]
                    px, py = n["x"] + n["vx"] * lead, n["y"] + n["vy"] * lead
                    row["other_prediction_error"] = _r(math.hypot(other["x"] - px, other["y"] - py), 3)
                    row["other_in_slots"] = True
                    break
        rows.append(row)
    return rows


def collision_rows(record: dict[str, Any], feasible_residual: float = 0.01) -> dict[str, Any] | None:
    """The forensic of one collided episode record: a summary and its per-step rows (None
    when the record has no collision or no trace)."""
    if not record.get("collided") or not record.get("forensic"):
        return None
    collision = record.get("collision") or {}
    rows = _step_rows(record["forensic"], collision)
    planned = [r for r in rows if r["residual"] is not None]
    driven = [r for r in planned if r["choice"] == "plan"]
    infeasible_driven = [r for r in driven if r["residual"] > feasible_residual]
    avoidable = [r for r in infeasible_driven if (r["feasible"] or 0) > 0]
    start_infeasible = [r for r in rows if r["reasons"] != "-"]
    pred = [r["other_prediction_error"] for r in rows if r["other_prediction_error"] is not None]
    early = [r["other_prediction_error"] for r in rows if r["other_prediction_error"] is not None
             and collision.get("time_s") is not None and collision["time_s"] - r["t"] >= EARLY_S]
    track = [r["tracking_error"] for r in rows if r["tracking_error"] is not None]
    traced = record["forensic"] and record["forensic"][0].get("ego") is not None
    seen = [r for r in rows if r.get("other_in_slots")]
    if not traced or collision.get("time_s") is None:
        seen_early = None
    else:
        seen_early = any(collision["time_s"] - r["t"] >= EARLY_S for r in seen)
    summary = {
        "planner": record.get("planner"), "lanes": record.get("lanes"), "density": record.get("density"),
        "seed": record.get("seed"), "step": record.get("collision_step"), "cause": record.get("collision_cause"),
        "other_id": (collision.get("other") or {}).get("id"),
        "other_speed": (collision.get("other") or {}).get("speed"),
        "ego_speed": (collision.get("ego") or {}).get("speed"),
        "steps_traced": len(rows),
        "driven_infeasible_steps": len(infeasible_driven),
        "driven_infeasible_with_feasible_sample": len(avoidable),
        "steps_without_feasible_sample": sum(r["feasible"] == 0 for r in planned),
        "infeasible_start_steps": len(start_infeasible),
        "brake_steps": sum(r["choice"] == "brake" for r in rows),
        "max_driven_residual": _r(max((r["residual"] for r in driven), default=None), 4),
        "min_feasible_samples": min((r["feasible"] for r in planned if r["feasible"] is not None), default=None),
        "max_tracking_error": _r(max(track, default=None), 3),
        "max_prediction_error": _r(max(pred, default=None), 3),
        "early_prediction_error": _r(max(early, default=None), 3),
        "hit_car_seen_early": seen_early,
    }
    summary["category"] = category(summary)
    return {"summary": summary, "steps": rows}


#: m: a constant-velocity prediction that misses the hit car's contact position by more than this is wrong
PREDICTION_ERROR_M = 1.0
#: s: predictions made at least this long before the contact are the ones judged
EARLY_S = 1.0

#: the categories of ``category``, in the order they are tried
CATEGORIES = ("drove_known_collision_with_feasible_alternative", "hit_car_seen_late",
              "prediction_wrong", "no_feasible_sample", "infeasible_start", "tracking_error",
              "feasible_plans_only")
#: m: a driven plan missed by more than this one step later is a tracking error
TRACKING_ERROR_M = 0.3


def category(summary: dict[str, Any]) -> str:
    """What most plausibly led to a collision, the first of ``CATEGORIES`` that applies:
    a plan known to collide was driven while a feasible one existed; the car that was hit filled
    no obstacle slot until less than ``EARLY_S`` s before the contact (the planner saw it too
    late); the constant-velocity prediction made
    ``EARLY_S`` s or more before the contact missed the hit car by more than
    ``PREDICTION_ERROR_M`` (it braked or changed lanes); a step had no feasible sample; a step
    started infeasible (a car already inside the collision ellipse); the ego ended more than
    ``TRACKING_ERROR_M`` from where a driven plan put it one step later; none of these (every
    driven plan feasible, the prediction and the tracking right: the collision ellipse did not
    keep the bodies apart)."""
    if summary["driven_infeasible_with_feasible_sample"]:
        return CATEGORIES[0]
    if summary["hit_car_seen_early"] is False:
        return CATEGORIES[1]
    if (summary["early_prediction_error"] or 0.0) > PREDICTION_ERROR_M:
        return CATEGORIES[2]
    if summary["steps_without_feasible_sample"]:
        return CATEGORIES[3]
    if summary["infeasible_start_steps"]:
        return CATEGORIES[4]
    if (summary["max_tracking_error"] or 0.0) > TRACKING_ERROR_M:
        return CATEGORIES[5]
    return CATEGORIES[6]
