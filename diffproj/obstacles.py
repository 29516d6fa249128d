"""Obstacle motion model: every obstacle keeps its velocity over the horizon."""

from __future__ import annotations


def predict_obstacles(obstacles, t):
    """Constant-velocity centres (x_o, y_o) = (x + vx t, y + vy t), each (K, num) in m.

    ``obstacles`` (K, 4) holds [x, y, vx, vy] (m, m/s) and ``t`` (num,) the sample times in
    s. Plain slicing and broadcasting, so NumPy inputs give NumPy outputs (dtype kept) and
    JAX inputs give JAX arrays.
    """
    return (obstacles[:, 0:1] + obstacles[:, 2:3] * t[None, :],
            obstacles[:, 1:2] + obstacles[:, 3:4] * t[None, :])
