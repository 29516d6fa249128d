"""Behavioural inputs p = [v_1..v_m, y_1..y_m]: layout helpers, the default grid, and the
clipping of inputs to their ranges (used by every sampler and by training)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from .config import BehaviourConfig
from .scene import Scene


def constant_behaviour(speeds, offsets, num_segments: int = 4) -> np.ndarray:
    """(B, 2m) inputs holding each (speed, offset) pair constant over all segments."""
    speeds = np.asarray(speeds, dtype=np.float64).reshape(-1, 1)
    offsets = np.asarray(offsets, dtype=np.float64).reshape(-1, 1)
    return np.concatenate([np.repeat(speeds, num_segments, 1), np.repeat(offsets, num_segments, 1)], 1)


GRID_SAMPLERS = ("road", "published")


def default_grid(scene: Scene, batch: int, *, speed_span: float = 16.0,
                 config: BehaviourConfig = BehaviourConfig(), speeds: tuple[float, float] | None = None) -> np.ndarray:
    """A speed x offset grid of at most ``batch`` inputs, offsets across the lane bounds.

    Speeds span v_des +- speed_span m/s (clipped at 0; the published grid), or the interval
    ``speeds`` (low, high) m/s when given (``road_grid``). The split keeps about 2 offsets per
    speed (batch 1000 -> 20 speeds x 50 offsets).
    """
    if batch < 1:
        raise ValueError(f"batch must be >= 1, got {batch}")
    n_speed, n_off = _grid_shape(batch)
    v_des = float(np.asarray(scene.v_des))
    lower, upper = (float(v) for v in np.asarray(scene.lanes))
    low, high = (v_des - speed_span, v_des + speed_span) if speeds is None else speeds
    speed_values = np.clip(np.linspace(low, high, n_speed), 0.0, None)
    offsets = np.linspace(lower, upper, n_off) if n_off > 1 else np.array([0.5 * (lower + upper)])
    sv, ov = np.meshgrid(speed_values, offsets, indexing="ij")
    return constant_behaviour(sv.ravel(), ov.ravel(), config.num_segments)


def _grid_shape(batch: int) -> tuple[int, int]:
    """(speeds, offsets) of the grid of at most ``batch`` inputs, in a 2 : 5 split."""
    n_speed = max(1, min(batch, int(round(math.sqrt(batch * 0.4)))))
    return n_speed, max(1, batch // n_speed)


def road_grid_size(batch: int) -> int:
    """How many rows ``default_grid`` and ``road_grid`` give for ``batch``: whole speeds x offsets."""
    n_speed, n_off = _grid_shape(batch)
    return n_speed * n_off


def road_grid(scene: Scene, batch: int, v_max: float, *, config: BehaviourConfig = BehaviourConfig()) -> np.ndarray:
    """The grid of ``default_grid`` with speeds from 0 (a stop) to ``v_max`` m/s: every speed a
    planner may drive, so that slow queues and standing traffic have samples that follow them."""
    return default_grid(scene, batch, config=config, speeds=(0.0, float(v_max)))


def grid_inputs(scene: Scene, batch: int, sampler: str, v_max: float, *, speed_span: float = 16.0,
                config: BehaviourConfig = BehaviourConfig()) -> np.ndarray:
    """The grid of ``sampler``: ``road`` (``road_grid``) or ``published`` (v_des +- speed_span)."""
    if sampler not in GRID_SAMPLERS:
        raise ValueError(f"unknown grid sampler {sampler!r}; known samplers are {list(GRID_SAMPLERS)}")
    if sampler == "road":
        return road_grid(scene, batch, v_max, config=config)
    return default_grid(scene, batch, speed_span=speed_span, config=config)


def clip_behaviour(p, lanes, v_max: float, num_segments: int):
    """Inputs p (..., 2m) with speeds clipped to [0, v_max] (m/s) and offsets to the lane
    bounds ``lanes`` (2,) [lower, upper] (m): the ranges every sampler draws from.

    NumPy in, NumPy out (float64 kept; ``lanes`` read as two floats); a JAX array or
    tracer gives a JAX array (``lanes`` may be traced, e.g. one road per training row).
    Clipped entries get a zero gradient.
    """
    m = int(num_segments)
    if isinstance(p, jax.Array) or isinstance(lanes, jax.Array):
        p = jnp.asarray(p)
        speeds = jnp.clip(p[..., :m], 0.0, v_max)
        offsets = jnp.clip(p[..., m:], lanes[0], lanes[1])
        return jnp.concatenate([speeds, offsets], axis=-1)
    lower, upper = (float(v) for v in np.asarray(lanes))
    p = np.array(p, dtype=np.float64, copy=True)
    p[..., :m] = np.clip(p[..., :m], 0.0, v_max)
    p[..., m:] = np.clip(p[..., m:], lower, upper)
    return p
