"""The paper's observation vector of a scene: what the learned planners' networks read.

For K obstacle slots it has 5 (K + 1) entries (55 for the default K = 10), a table of
K + 1 rows [., ., vx, vy, heading] flattened row by row. Row 0 is the ego, with the lane
bounds [upper, lower] (m) in the position columns; rows 1..K are the neighbours [x, y]
(m, ego-relative), velocities in m/s, heading in rad. Empty slots are zero rows, flagged by
the mask, never a copy of another vehicle. The ego acceleration is not observed.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..scene import Scene, SceneError, validate_scene

OBS_COLS = 5  # [x, y, vx, vy, heading] per row
DEFAULT_SLOTS = 10  # obstacle slots of the default ProjectionConfig


def observation_size(max_obstacles: int = DEFAULT_SLOTS) -> int:
    """Entries of the observation of a scene with ``max_obstacles`` slots: 5 (K + 1)."""
    return OBS_COLS * (int(max_obstacles) + 1)


OBS_SIZE = observation_size()  # 55


def _heading(vx: np.ndarray, vy: np.ndarray) -> np.ndarray:
    return np.where(np.hypot(vx, vy) > 0, np.arctan2(vy, vx), 0.0)


def to_observation(scene: Scene, max_obstacles: int = DEFAULT_SLOTS) -> tuple[np.ndarray, np.ndarray]:
    """(observation (5 (K + 1),), neighbour mask (K,)) float64 for a scene with exactly
    K = ``max_obstacles`` obstacle slots (the planner's ``projection.problem.max_obstacles``)."""
    obs = np.asarray(scene.obstacles, dtype=np.float64)
    if obs.shape[0] != max_obstacles:
        raise SceneError(f"to_observation needs {max_obstacles} obstacle slots, got {obs.shape[0]}")
    mask = np.asarray(scene.mask, dtype=np.float64)
    ego = np.asarray(scene.ego, dtype=np.float64)
    lower, upper = np.asarray(scene.lanes, dtype=np.float64)
    table = np.zeros((max_obstacles + 1, OBS_COLS))
    table[0] = [upper, lower, ego[0], ego[1], _heading(ego[0], ego[1])]
    table[1:, :4] = obs
    table[1:, 4] = _heading(obs[:, 2], obs[:, 3])
    table[1:] *= mask[:, None]
    return table.reshape(-1), mask.copy()


def from_observation(observation: Any, mask: Any = None, *, v_des: float = 20.0,
                     max_obstacles: int = DEFAULT_SLOTS) -> Scene:
    """The scene of an observation (inverse of ``to_observation``; headings, being derived
    from the velocities, are ignored). ``mask`` (K,) marks real neighbours (default: every
    row is one); the acceleration, not observed, is zero; ``v_des`` in m/s."""
    size = observation_size(max_obstacles)
    vec = np.asarray(observation, dtype=np.float64)
    if vec.shape != (size,):
        raise SceneError(f"observation must have shape ({size},), got {vec.shape}")
    if not np.all(np.isfinite(vec)):
        raise SceneError("observation contains NaN or inf")
    table = vec.reshape(max_obstacles + 1, OBS_COLS)
    m = np.ones(max_obstacles) if mask is None else np.asarray(mask, dtype=np.float64)
    if m.shape != (max_obstacles,):
        raise SceneError(f"observation mask must have shape ({max_obstacles},), got {m.shape}")
    upper, lower, vx, vy = table[0, :4]
    scene = Scene(ego=np.array([vx, vy, 0.0, 0.0]), lanes=np.array([lower, upper]),
                  obstacles=table[1:, :4] * m[:, None], mask=m, v_des=np.asarray(float(v_des)))
    validate_scene(scene, name="observation")
    return scene
