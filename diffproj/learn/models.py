"""Networks (equinox): the CVAE of the supervised planner and the MLP of the self-supervised one.

Both map an observation (the 55-entry vector of ``scene.to_observation``) to 30 outputs:
8 behavioural inputs p = [v_1..v_4, y_1..y_4] and 22 coefficient-space multipliers (the
projection's warm start). Speeds are squashed to [0, v_max] with a sigmoid; offsets and
multipliers are unbounded. Hidden layers are Linear -> LayerNorm -> ReLU: LayerNorm instead
of the published BatchNorm, so a network has no batch statistics to carry and behaves the
same at batch 1 and at batch 8000.
"""

from __future__ import annotations

from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp

from ..config import _ConfigMixin, _f
from ..scene import OBS_SIZE

NUM_INPUTS = 8
NUM_MULTIPLIERS = 22
NUM_OUTPUTS = NUM_INPUTS + NUM_MULTIPLIERS
TRAJECTORY_SIZE = 200  # 100 x then 100 y


@dataclass(frozen=True)
class ModelConfig(_ConfigMixin):
    hidden: int = _f(256, "-", "width of each hidden layer")
    depth: int = _f(3, "-", "hidden layers")
    latent: int = _f(2, "-", "CVAE latent dimension")
    v_max: float = _f(30.0, "m/s", "speeds are sigmoid(.) x v_max")
    position_scale: float = _f(50.0, "m", "positions are divided by this before the network")
    velocity_scale: float = _f(20.0, "m/s", "velocities are divided by this before the network")
    multiplier_scale: float = _f(100.0, "-", "the multiplier outputs are multiplied by this")


def observation_features(obs, config: ModelConfig):
    """Scale the (..., 55) observation: rows [x, y, vx, vy, heading]; row 0 holds the lane
    bounds in the position columns."""
    obs = jnp.asarray(obs)
    table = obs.reshape(obs.shape[:-1] + (11, 5))
    scale = jnp.asarray([config.position_scale, config.position_scale, config.velocity_scale,
                         config.velocity_scale, 1.0], obs.dtype)
    return (table / scale).reshape(obs.shape)


def trajectory_features(traj, config: ModelConfig):
    return jnp.asarray(traj) / config.position_scale


class _Block(eqx.Module):
    linear: eqx.nn.Linear
    norm: eqx.nn.LayerNorm

    def __call__(self, x):
        return jax.nn.relu(self.norm(self.linear(x)))


class MLP(eqx.Module):
    blocks: tuple
    head: eqx.nn.Linear

    def __init__(self, in_size: int, out_size: int, hidden: int, depth: int, *, key):
        keys = jax.random.split(key, depth + 1)
        sizes = [in_size] + [hidden] * depth
        self.blocks = tuple(_Block(eqx.nn.Linear(a, b, key=k), eqx.nn.LayerNorm(b))
                            for a, b, k in zip(sizes[:-1], sizes[1:], keys[:-1]))
        self.head = eqx.nn.Linear(sizes[-1], out_size, key=keys[-1])

    def __call__(self, x):
        for block in self.blocks:
            x = block(x)
        return self.head(x)


def split_outputs(raw, config: ModelConfig):
    """(p (..., 8), lam (..., 22)) from raw network outputs (..., 30)."""
    speeds = jax.nn.sigmoid(raw[..., :4]) * config.v_max
    offsets = raw[..., 4:NUM_INPUTS] * config.position_scale * 0.2
    lam = raw[..., NUM_INPUTS:] * config.multiplier_scale
    return jnp.concatenate([speeds, offsets], axis=-1), lam


class CVAE(eqx.Module):
    """Encoder q(z | obs, expert trajectory) and decoder p(outputs | z, obs). Single samples;
    vmap over a batch."""

    config: ModelConfig = eqx.field(static=True)
    encoder: MLP
    decoder: MLP

    def __init__(self, config: ModelConfig = ModelConfig(), *, key):
        k1, k2 = jax.random.split(key)
        self.config = config
        self.encoder = MLP(OBS_SIZE + TRAJECTORY_SIZE, 2 * config.latent, config.hidden, config.depth, key=k1)
        self.decoder = MLP(OBS_SIZE + config.latent, NUM_OUTPUTS, config.hidden, config.depth, key=k2)

    def encode(self, obs, traj):
        """(mean (latent,), std (latent,)) of q(z | obs, traj)."""
        h = self.encoder(jnp.concatenate([observation_features(obs, self.config),
                                          trajectory_features(traj, self.config)]))
        mean, raw = jnp.split(h, 2)
        return mean, jax.nn.softplus(raw) + 1e-4

    def decode(self, z, obs):
        """(p (8,), lam (22,)) for latent z and observation obs."""
        raw = self.decoder(jnp.concatenate([z, observation_features(obs, self.config)]))
        return split_outputs(raw, self.config)


class BehaviourMLP(eqx.Module):
    """obs -> (p, lam); at inference p is the mean of a Gaussian with fixed diagonal std."""

    config: ModelConfig = eqx.field(static=True)
    net: MLP

    def __init__(self, config: ModelConfig = ModelConfig(), *, key):
        self.config = config
        self.net = MLP(OBS_SIZE, NUM_OUTPUTS, config.hidden, config.depth, key=key)

    def __call__(self, obs):
        return split_outputs(self.net(observation_features(obs, self.config)), self.config)
