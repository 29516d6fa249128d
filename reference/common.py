"""Small NumPy helpers shared by the reference solvers and verify/ (float64 throughout)."""

from __future__ import annotations

import numpy as np

from diffproj.config import BehaviourConfig
from diffproj.qp import equality_rhs


def equality_rhs_np(ego, behaviour_config: BehaviourConfig = BehaviourConfig()) -> np.ndarray:
    """b (7,) = [0, vx, ax, 0, vy, ay, 0] for ego (4,) [vx, vy, ax, ay], as float64 NumPy."""
    b = equality_rhs(np.asarray(ego, dtype=np.float64), behaviour_config.terminal_lateral_velocity)
    return np.asarray(b, dtype=np.float64)


def obstacle_trajectories(scene, t) -> tuple[np.ndarray, np.ndarray]:
    """Predicted centres (x_o, y_o), each (k, num) in m, of the k obstacles with mask == 1,
    moving at constant velocity: x_o(t) = x + vx t, y_o(t) = y + vy t; t (num,) in s."""
    obs = np.asarray(scene.obstacles, dtype=np.float64).reshape(-1, 4)
    mask = np.asarray(scene.mask, dtype=np.float64).reshape(-1) > 0.5
    obs = obs[mask]
    t = np.asarray(t, dtype=np.float64)
    return obs[:, 0:1] + obs[:, 2:3] * t[None, :], obs[:, 1:2] + obs[:, 3:4] * t[None, :]
