"""Small NumPy helpers shared by verify/ and the reference solvers (float64 throughout).

They live in verify/ because verify/ sits below reference/: reference/ may import them,
verify/ never imports reference/.
"""

from __future__ import annotations

import numpy as np

from diffproj.config import BehaviourConfig

from verify.judge import equality_rhs, obstacle_centres


def equality_rhs_np(ego, behaviour_config: BehaviourConfig = BehaviourConfig()) -> np.ndarray:
    """b (7,) = [0, vx, ax, 0, vy, ay, 0] for ego (4,) [vx, vy, ax, ay] (m/s, m/s^2).

    Same layout as diffproj.qp.equality_rhs (x(0), xd(0), xdd(0), y(0), yd(0), ydd(0),
    yd(T)), but pure NumPy float64 and written from the definition (``verify.judge``): that
    one goes through jnp and would round to float32 when JAX's x64 mode is off. The last
    entry exists only with terminal_lateral_velocity.
    """
    return equality_rhs(ego, behaviour_config)


def obstacle_trajectories(scene, t) -> tuple[np.ndarray, np.ndarray]:
    """Predicted centres (x_o, y_o), each (k, num) in m, of the k obstacles with mask == 1,
    moving at constant velocity: x_o(t) = x + vx t, y_o(t) = y + vy t; t (num,) in s
    (``verify.judge.obstacle_centres``, not diffproj's prediction)."""
    return obstacle_centres(scene, t)


def relative_max_distance(a, b) -> np.ndarray:
    """max_i |a_i - b_i| / max(1, max_i |b_i|) over the last axis (b the reference), float64:
    the relative max-norm distance reference.compare reports between two xi."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.max(np.abs(a - b), axis=-1) / np.maximum(1.0, np.max(np.abs(b), axis=-1))
