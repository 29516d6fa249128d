"""Contacts logged where highway-env flags them, and the cause of each ego collision.

highway-env decides collisions in ``Road.step``: every vehicle moves, then each pair goes
through ``handle_collisions``. A pair that overlaps is marked crashed at once; a pair that
would overlap within the step (at constant velocity) gets an ``impact`` push, applied and
marked crashed at the start of the next step. Both happen after the move and before any
push-apart, so ``ContactRoad`` (an upstream ``Road`` with its ``step`` re-run pair by pair)
snapshots the two vehicles right at that call. Every vehicle carries ``diffproj_id`` (its
index in ``road.vehicles`` at reset; the ego is 0).

Causes of an ego contact (``classify``):

- ``into_crashed_or_stopped``: the other car was already crashed, or moved slower than
  ``STOPPED_SPEED``, and was not behind the ego;
- ``ego_into_car_ahead`` / ``rear_ended_by_traffic``: the boxes closed along the road, the
  other car ahead of / behind the ego;
- ``side_ego_lane_change`` / ``side_other_lane_change``: the boxes closed across the road,
  and the ego / the other car contributed more of the lateral closing speed.

The axis along which the boxes closed is the one that was still open at the start of the
step (both open: the one that closed last; both already overlapping: the shallower one).
Boxes are the axis-aligned hulls of the rotated 5 m x 2 m bodies.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from highway_env.road.road import Road

CAUSES = ("rear_ended_by_traffic", "ego_into_car_ahead", "side_ego_lane_change",
          "side_other_lane_change", "into_crashed_or_stopped")
STOPPED_SPEED = 1.0  # m/s: a car slower than this counts as standing in the road


def _state(vehicle) -> dict[str, Any]:
    vel = np.asarray(vehicle.velocity, dtype=float)
    lane = getattr(vehicle, "lane_index", None)
    target = getattr(vehicle, "target_lane_index", None)
    return {
        "id": int(getattr(vehicle, "diffproj_id", -1)),
        "x": float(vehicle.position[0]), "y": float(vehicle.position[1]),
        "heading": float(vehicle.heading), "speed": float(vehicle.speed),
        "vx": float(vel[0]), "vy": float(vel[1]),
        "lane": None if lane is None else int(lane[2]),
        "target_lane": None if target is None else int(target[2]),
        "length": float(vehicle.LENGTH), "width": float(vehicle.WIDTH),
    }


def _half_extents(s: dict[str, Any]) -> tuple[float, float]:
    """Half-sizes (along x, along y) in m of the axis-aligned hull of a rotated body."""
    c, n = abs(math.cos(s["heading"])), abs(math.sin(s["heading"]))
    return 0.5 * s["length"] * c + 0.5 * s["width"] * n, 0.5 * s["length"] * n + 0.5 * s["width"] * c


def _gaps(a: dict[str, Any], b: dict[str, Any]) -> tuple[float, float]:
    """Clearance (m) between the two hulls along x and along y (< 0: they overlap on that axis)."""
    ax, ay = _half_extents(a)
    bx, by = _half_extents(b)
    return abs(b["x"] - a["x"]) - ax - bx, abs(b["y"] - a["y"]) - ay - by


def contact_axis(ego_before, other_before, ego_now, other_now) -> str:
    """'longitudinal' or 'lateral': the axis along which the two bodies came together."""
    gx0, gy0 = _gaps(ego_before, other_before)
    gx1, gy1 = _gaps(ego_now, other_now)
    if gy0 < 0 <= gx0:
        return "longitudinal"
    if gx0 < 0 <= gy0:
        return "lateral"
    if gx0 >= 0 and gy0 >= 0:  # a corner approach: the axis that closed last decides
        tx = gx0 / (gx0 - gx1) if gx0 > gx1 else math.inf
        ty = gy0 / (gy0 - gy1) if gy0 > gy1 else math.inf
        return "longitudinal" if tx >= ty else "lateral"
    return "longitudinal" if gx0 >= gy0 else "lateral"  # overlapping already: the shallower axis


def classify(ego_before, other_before, ego_now, other_now, other_was_crashed: bool) -> tuple[str, str]:
    """(cause, axis) of a contact between the ego and another car (states from ``_state``)."""
    axis = contact_axis(ego_before, other_before, ego_now, other_now)
    dx = other_now["x"] - ego_now["x"]
    behind = axis == "longitudinal" and dx < 0
    if not behind and (other_was_crashed or abs(other_now["speed"]) < STOPPED_SPEED):
        return "into_crashed_or_stopped", axis
    if axis == "longitudinal":
        return ("ego_into_car_ahead" if dx >= 0 else "rear_ended_by_traffic"), axis
    side = 1.0 if other_now["y"] >= ego_now["y"] else -1.0
    ego_closing = ego_now["vy"] * side
    other_closing = -other_now["vy"] * side
    return ("side_ego_lane_change" if ego_closing >= other_closing else "side_other_lane_change"), axis


class ContactRoad(Road):
    """Upstream ``Road`` whose ``step`` logs each pair contact as highway-env flags it.

    ``time`` (s) counts simulated time since reset; ``crash_time[id]`` is when each vehicle
    was first marked crashed; ``contacts`` lists every contact that changed a vehicle's
    state (a new crash or a new impact push), with both vehicles' states at that moment.
    """

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.time = 0.0
        self.sim_steps = 0
        self.contacts: list[dict[str, Any]] = []
        self.crash_time: dict[int, float] = {}
        self.partners: dict[int, set[int]] = {}
        self.first_step_time: float | None = None

    def _mark_crashes(self) -> None:
        for v in self.vehicles:
            vid = int(getattr(v, "diffproj_id", -1))
            if v.crashed and vid not in self.crash_time:
                self.crash_time[vid] = self.time

    def step(self, dt: float) -> None:
        self._mark_crashes()  # cars crashed before this step (e.g. placed crashed)
        before = {id(v): _state(v) for v in self.vehicles}
        for vehicle in self.vehicles:
            vehicle.step(dt)
        self.time += dt
        self.sim_steps += 1
        if self.sim_steps == 1:
            self.first_step_time = self.time
        self._mark_crashes()  # pushes from the previous step's predicted contacts
        for i, vehicle in enumerate(self.vehicles):
            for other in self.vehicles[i + 1:]:
                flags = (vehicle.crashed, other.crashed, vehicle.impact, other.impact)
                vehicle.handle_collisions(other, dt)
                if (vehicle.crashed, other.crashed) != flags[:2] or vehicle.impact is not flags[2] \
                        or other.impact is not flags[3]:
                    self._log(vehicle, other, flags, before)
            for other in self.objects:
                vehicle.handle_collisions(other, dt)

    def _log(self, a, b, flags, before) -> None:
        ia, ib = int(getattr(a, "diffproj_id", -1)), int(getattr(b, "diffproj_id", -1))
        first_time = ib not in self.partners.get(ia, ())
        self.partners.setdefault(ia, set()).add(ib)
        self.partners.setdefault(ib, set()).add(ia)
        if first_time:  # a pair that stays in contact is logged once
            self._append(a, b, ia, ib, flags, before)
        for vid, v, was_crashed, old_impact in ((ia, a, flags[0], flags[2]), (ib, b, flags[1], flags[3])):
            if (v.crashed and not was_crashed) or v.impact is not old_impact:
                self.crash_time.setdefault(vid, self.time)  # flagged now (an impact crashes it next step)

    def _append(self, a, b, ia, ib, flags, before) -> None:
        self.contacts.append({
            "time_s": self.time, "sim_step": self.sim_steps,
            "a": _state(a), "b": _state(b),
            "a_before": before.get(id(a)) or _state(a), "b_before": before.get(id(b)) or _state(b),
            "a_was_crashed": bool(flags[0]), "b_was_crashed": bool(flags[1]),
            "a_crash_time_s": self.crash_time.get(ia), "b_crash_time_s": self.crash_time.get(ib),
        })


def _rounded(state: dict[str, Any]) -> dict[str, Any]:
    return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in state.items()
            if k not in ("length", "width")}


def ego_collision(road, ego_id: int = 0) -> dict[str, Any] | None:
    """The ego's first logged contact as a record entry (cause, the other car, both poses)."""
    for c in getattr(road, "contacts", ()):
        if ego_id not in (c["a"]["id"], c["b"]["id"]):
            continue
        mine, theirs = ("a", "b") if c["a"]["id"] == ego_id else ("b", "a")
        cause, axis = classify(c[f"{mine}_before"], c[f"{theirs}_before"], c[mine], c[theirs],
                               c[f"{theirs}_was_crashed"])
        ego, other = c[mine], c[theirs]
        crash_time = c[f"{theirs}_crash_time_s"] if c[f"{theirs}_was_crashed"] else None
        return {
            "cause": cause, "axis": axis, "time_s": round(c["time_s"], 4), "sim_step": c["sim_step"],
            "dx": round(other["x"] - ego["x"], 4), "dy": round(other["y"] - ego["y"], 4),
            "ego": _rounded(ego),
            "other": _rounded(other) | {"crashed_before": bool(c[f"{theirs}_was_crashed"]),
                                        "crash_time_s": None if crash_time is None else round(crash_time, 4)},
        }
    return None


def traffic_crash_counts(road, ego_id: int = 0) -> dict[str, int]:
    """Crashed non-ego cars at the end: all of them, and those that never touched the ego;
    plus how many of the latter were crashed in the very first simulation step."""
    crashed = [int(getattr(v, "diffproj_id", -1)) for v in road.vehicles
               if v.crashed and int(getattr(v, "diffproj_id", -1)) != ego_id]
    partners = getattr(road, "partners", {})
    times = getattr(road, "crash_time", {})
    first = getattr(road, "first_step_time", None)
    alone = [i for i in crashed if ego_id not in partners.get(i, set())]
    return {
        "traffic_crashes": len(crashed),
        "traffic_crashes_without_ego": len(alone),
        "traffic_crashes_first_step": sum(1 for i in alone if first is not None and times.get(i, math.inf) <= first + 1e-9),
    }
