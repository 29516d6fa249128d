"""Checks that a scene can be satisfied at all: the initial state is pinned by A xi = b, so
constraints violated at t = 0 cannot be repaired by any trajectory.

Such a scene is not bad input: ``diffproj plan`` still plans it (the projection then
minimises the violation) and reports the status ``infeasible_start`` with the conflicts
of ``start_conflicts``; ``reference.compare`` lists it apart from the comparisons."""

from __future__ import annotations

import numpy as np

from .config import ProjectionConfig
from .scene import Scene, SceneError


class InfeasibleSceneError(SceneError):
    """The scene violates a constraint at t = 0 (no trajectory can satisfy it)."""


def infeasibility_reasons(scene: Scene, config: ProjectionConfig = ProjectionConfig()) -> list[str]:
    """Human-readable reasons why the pinned initial state violates a constraint ([] if none)."""
    reasons = []
    ego = np.asarray(scene.ego, dtype=np.float64)
    lower, upper = np.asarray(scene.lanes, dtype=np.float64)
    if not lower <= 0.0 <= upper:
        reasons.append(f"the ego (y = 0) is outside the lane bounds [{lower}, {upper}] at t = 0")
    speed = float(np.hypot(ego[0], ego[1]))
    if speed > config.problem.v_max:
        reasons.append(f"initial speed {speed:.3f} m/s exceeds v_max = {config.problem.v_max} m/s")
    if speed < config.problem.v_min:
        reasons.append(f"initial speed {speed:.3f} m/s is below v_min = {config.problem.v_min} m/s")
    accel = float(np.hypot(ego[2], ego[3]))
    if accel > config.problem.a_max:
        reasons.append(f"initial acceleration {accel:.3f} m/s^2 exceeds a_max = {config.problem.a_max} m/s^2")
    obs = np.asarray(scene.obstacles, dtype=np.float64)
    mask = np.asarray(scene.mask) > 0
    for i in np.flatnonzero(mask):
        r2 = (obs[i, 0] / config.problem.ellipse_a) ** 2 + (obs[i, 1] / config.problem.ellipse_b) ** 2
        if r2 < 1.0:
            reasons.append(f"obstacle {int(i)} at ({obs[i, 0]:.2f}, {obs[i, 1]:.2f}) m overlaps the ego's "
                           f"collision ellipse ({config.problem.ellipse_a} x {config.problem.ellipse_b} m) at t = 0")
    return reasons


def start_conflicts(scene: Scene, config: ProjectionConfig = ProjectionConfig()) -> list[dict]:
    """Structured form of ``infeasibility_reasons``: one dict per violated constraint at
    t = 0 with ``kind`` ("lane" | "speed" | "acceleration" | "obstacle"), ``message`` and,
    for obstacles, ``obstacle`` (the slot index in ``scene.obstacles``, which is the
    index in the scene file's ``obstacles`` list)."""
    out = []
    for reason in infeasibility_reasons(scene, config):
        if reason.startswith("obstacle "):
            index = int(reason.split()[1])
            out.append({"kind": "obstacle", "obstacle": index, "message": reason})
        elif "lane" in reason:
            out.append({"kind": "lane", "message": reason})
        elif "speed" in reason:
            out.append({"kind": "speed", "message": reason})
        else:
            out.append({"kind": "acceleration", "message": reason})
    return out


def check_feasible(scene: Scene, config: ProjectionConfig = ProjectionConfig(), *, name: str = "scene") -> None:
    reasons = infeasibility_reasons(scene, config)
    if reasons:
        raise InfeasibleSceneError(f"scene {name!r} is infeasible: " + "; ".join(reasons))
