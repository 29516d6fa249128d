"""Small NumPy helpers shared by verify/ and the reference solvers (float64 throughout).

They live in verify/ because verify/ sits below reference/: reference/ may import them,
verify/ never imports reference/.
"""

from __future__ import annotations

import numpy as np

from diffproj.config import BehaviourConfig
from diffproj.obstacles import predict_obstacles


def equality_rhs_np(ego, behaviour_config: BehaviourConfig = BehaviourConfig()) -> np.ndarray:
    """b (7,) = [0, vx, ax, 0, vy, ay, 0] for ego (4,) [vx, vy, ax, ay] (m/s, m/s^2).

    Same layout as diffproj.qp.equality_rhs (x(0), xd(0), xdd(0), y(0), yd(0), ydd(0),
    yd(T)), but pure NumPy float64: that one goes through jnp and would round to float32
    when JAX's x64 mode is off. The last entry exists only with terminal_lateral_velocity.
    """
    vx, vy, ax, ay = np.asarray(ego, dtype=np.float64).reshape(4)
    b = [0.0, vx, ax, 0.0, vy, ay]
    if behaviour_config.terminal_lateral_velocity:
        b.append(0.0)
    return np.array(b, dtype=np.float64)


def obstacle_trajectories(scene, t) -> tuple[np.ndarray, np.ndarray]:
    """Predicted centres (x_o, y_o), each (k, num) in m, of the k obstacles with mask == 1,
    moving at constant velocity: x_o(t) = x + vx t, y_o(t) = y + vy t; t (num,) in s."""
    obs = np.asarray(scene.obstacles, dtype=np.float64).reshape(-1, 4)
    mask = np.asarray(scene.mask, dtype=np.float64).reshape(-1) > 0.5
    return predict_obstacles(obs[mask], np.asarray(t, dtype=np.float64))


def relative_max_distance(a, b) -> np.ndarray:
    """max_i |a_i - b_i| / max(1, max_i |b_i|) over the last axis (b the reference), float64:
    the relative max-norm distance reference.compare reports between two xi."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.max(np.abs(a - b), axis=-1) / np.maximum(1.0, np.max(np.abs(b), axis=-1))
