"""Scenes: one planning instant in the road-aligned frame, ego at the origin.

``Scene`` is a pytree of arrays (so it can be vmapped and jitted); ``make_scene`` builds a
validated one and ``validate_scene`` checks shapes and values, raising ``SceneError`` (a
``ValueError``) that names the scene and the field. The JSON exchange format, its reader
and the built-in scenes are ``diffproj.scene_json``; the networks' observation vector is
``diffproj.learn.observation``.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Sequence

import numpy as np


class SceneError(ValueError):
    """A scene (or scene file) that cannot be used; the message names scene and field."""


class Scene(NamedTuple):
    """Arrays describing one scene. Units: m, m/s, m/s^2.

    ego: (4,) [vx, vy, ax, ay] of the ego in the road frame.
    lanes: (2,) [lower, upper] bounds on the ego centre's lateral position y.
    obstacles: (K, 4) [x, y, vx, vy]; positions relative to the ego, velocities absolute.
    mask: (K,) 1.0 for a real neighbour, 0.0 for an empty slot.
    v_des: () desired cruising speed for the meta-cost.
    """

    ego: Any
    lanes: Any
    obstacles: Any
    mask: Any
    v_des: Any

    @property
    def num_slots(self) -> int:
        return int(np.shape(self.obstacles)[-2])

    def astype(self, dtype: Any) -> "Scene":
        import jax.numpy as jnp

        return Scene(*(jnp.asarray(a, dtype=dtype) for a in self))


def make_scene(
    *,
    lanes: tuple[float, float],
    ego: Sequence[float] = (10.0, 0.0, 0.0, 0.0),
    obstacles: Sequence[Sequence[float]] = (),
    v_des: float = 20.0,
    max_obstacles: int = 10,
    name: str = "scene",
) -> Scene:
    """Build a validated float64 NumPy ``Scene``; obstacles are padded to ``max_obstacles``."""
    obs = np.asarray(obstacles, dtype=np.float64).reshape(-1, 4) if len(obstacles) else np.zeros((0, 4))
    if obs.shape[0] > max_obstacles:
        raise SceneError(f"scene {name!r}: field 'obstacles' has {obs.shape[0]} entries, "
                         f"more than the planner's {max_obstacles} slots")
    padded = np.zeros((max_obstacles, 4))
    padded[: obs.shape[0]] = obs
    mask = np.zeros(max_obstacles)
    mask[: obs.shape[0]] = 1.0
    ego_arr = np.asarray(ego, dtype=np.float64)
    if ego_arr.shape == (2,):
        ego_arr = np.concatenate([ego_arr, np.zeros(2)])
    scene = Scene(ego=ego_arr, lanes=np.asarray(lanes, dtype=np.float64), obstacles=padded,
                  mask=mask, v_des=np.asarray(v_des, dtype=np.float64))
    validate_scene(scene, name=name)
    return scene


def validate_scene(scene: Scene, *, name: str = "scene", max_obstacles: int | None = None) -> None:
    """Check shapes and values of a concrete scene; raise ``SceneError`` naming the field."""
    shapes = {"ego": (4,), "lanes": (2,), "v_des": ()}
    for field_name, shape in shapes.items():
        arr = np.asarray(getattr(scene, field_name))
        if arr.shape != shape:
            raise SceneError(f"scene {name!r}: field {field_name!r} must have shape {shape}, got {arr.shape}")
    obs = np.asarray(scene.obstacles)
    mask = np.asarray(scene.mask)
    if obs.ndim != 2 or obs.shape[1] != 4:
        raise SceneError(f"scene {name!r}: field 'obstacles' must have shape (K, 4), got {obs.shape}")
    if mask.shape != (obs.shape[0],):
        raise SceneError(f"scene {name!r}: field 'mask' must have shape ({obs.shape[0]},), got {mask.shape}")
    if max_obstacles is not None and obs.shape[0] != max_obstacles:
        raise SceneError(f"scene {name!r}: field 'obstacles' has {obs.shape[0]} slots, "
                         f"the planner expects {max_obstacles}")
    for field_name in ("ego", "lanes", "v_des", "obstacles", "mask"):
        arr = np.asarray(getattr(scene, field_name), dtype=np.float64)
        if not np.all(np.isfinite(arr)):
            raise SceneError(f"scene {name!r}: field {field_name!r} contains NaN or inf")
    if not np.all((mask == 0.0) | (mask == 1.0)):
        raise SceneError(f"scene {name!r}: field 'mask' must contain only 0 and 1")
    lower, upper = np.asarray(scene.lanes, dtype=np.float64)
    if not lower < upper:
        raise SceneError(f"scene {name!r}: field 'lanes' needs lower < upper, got lower={lower}, upper={upper}")
    if float(np.asarray(scene.v_des)) < 0:
        raise SceneError(f"scene {name!r}: field 'v_des' must be >= 0")

