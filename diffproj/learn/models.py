"""Networks (equinox): the CVAE of the supervised planner and the MLP of the self-supervised one.

Both map an observation (``learn.observation.to_observation``; 5 x (K + 1) entries for K
obstacle slots) to 2m + 2n outputs: the behavioural inputs p = [v_1..v_m, y_1..y_m] and the
coefficient-space multipliers (the projection's warm start). The sizes are fields of
``ModelConfig``, set from a ``PlannerConfig`` by ``ModelConfig.for_planner``; their defaults
(m = 4 segments, n = 11 coefficients, K = 10 slots, 100 samples) are those of the default
``PlannerConfig``, which is what weight files written before the sizes were stored hold. Speeds are squashed to [0, v_max] with a sigmoid; offsets and
multipliers are unbounded. Hidden layers are Linear -> LayerNorm -> ReLU: LayerNorm instead
of the published BatchNorm, so a network has no batch statistics to carry and behaves the
same at batch 1 and at batch 8000.
"""

from __future__ import annotations

from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp

from ..config import PlannerConfig, ConfigMixin, unit_field, require
from .observation import OBS_COLS, observation_size

_DEFAULT = PlannerConfig()


@dataclass(frozen=True)
class ModelConfig(ConfigMixin):
    hidden: int = unit_field(256, "neurons", "width of each hidden layer (Linear -> LayerNorm -> ReLU)")
    depth: int = unit_field(3, "-", "hidden layers")
    latent: int = unit_field(2, "-", "CVAE latent dimension")
    v_max: float = unit_field(30.0, "m/s", "speeds are sigmoid(.) x v_max")
    position_scale: float = unit_field(50.0, "m", "positions are divided by this before the network")
    velocity_scale: float = unit_field(20.0, "m/s", "velocities are divided by this before the network")
    multiplier_scale: float = unit_field(100.0, "-", "the multiplier outputs are multiplied by this")
    num_inputs: int = unit_field(_DEFAULT.behaviour.num_inputs, "-",
                         "behavioural inputs p: 2 x behaviour.num_segments")
    num_multipliers: int = unit_field(2 * _DEFAULT.basis.num_coefficients, "-",
                              "projection multipliers lam: 2 x basis.num_coefficients")
    observation_size: int = unit_field(observation_size(_DEFAULT.projection.problem.max_obstacles), "-",
                               "observation entries: 5 x (projection.problem.max_obstacles + 1)")
    trajectory_size: int = unit_field(2 * _DEFAULT.basis.num_samples, "-",
                              "expert trajectory entries: basis.num_samples x, then as many y (m)")

    def __post_init__(self) -> None:
        cls = type(self)
        for name in ("hidden", "depth", "latent", "num_inputs", "num_multipliers", "observation_size",
                     "trajectory_size"):
            v = getattr(self, name)
            require(isinstance(v, int) and not isinstance(v, bool) and v >= 1, cls, name,
                     f"must be an integer >= 1, got {v!r}")
        require(self.num_inputs % 2 == 0, cls, "num_inputs", "must be even (speeds, then offsets)")
        require(self.observation_size % OBS_COLS == 0, cls, "observation_size",
                 f"must be a multiple of {OBS_COLS} (one row per vehicle)")

    @property
    def num_outputs(self) -> int:
        """Network outputs: the inputs p, then the multipliers lam."""
        return self.num_inputs + self.num_multipliers

    def for_planner(self, planner: PlannerConfig) -> "ModelConfig":
        """This config with the sizes and v_max of ``planner`` (the shapes a network driving
        or trained with that planner configuration must have)."""
        return self.replace(num_inputs=planner.behaviour.num_inputs,
                            num_multipliers=2 * planner.basis.num_coefficients,
                            observation_size=observation_size(planner.projection.problem.max_obstacles),
                            trajectory_size=2 * planner.basis.num_samples, v_max=planner.projection.problem.v_max)

    def shape_mismatch(self, planner: PlannerConfig) -> list[str]:
        """'field: network N, planner M' for every size that differs from ``planner``'s."""
        fitted = self.for_planner(planner)
        return [f"{name}: network {getattr(self, name)}, planner {getattr(fitted, name)}"
                for name in ("num_inputs", "num_multipliers", "observation_size", "trajectory_size")
                if getattr(self, name) != getattr(fitted, name)]


def observation_features(obs, config: ModelConfig):
    """Scale the (..., 5 (K + 1)) observation: rows [x, y, vx, vy, heading]; row 0 holds the
    lane bounds in the position columns."""
    obs = jnp.asarray(obs)
    table = obs.reshape(obs.shape[:-1] + (-1, OBS_COLS))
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
    """(p (..., 2m), lam (..., 2n)) from raw network outputs (..., 2m + 2n)."""
    m, inputs = config.num_inputs // 2, config.num_inputs
    speeds = jax.nn.sigmoid(raw[..., :m]) * config.v_max
    offsets = raw[..., m:inputs] * config.position_scale * 0.2
    lam = raw[..., inputs:] * config.multiplier_scale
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
        self.encoder = MLP(config.observation_size + config.trajectory_size, 2 * config.latent, config.hidden,
                           config.depth, key=k1)
        self.decoder = MLP(config.observation_size + config.latent, config.num_outputs, config.hidden,
                           config.depth, key=k2)

    def encode(self, obs, traj):
        """(mean (latent,), std (latent,)) of q(z | obs, traj)."""
        h = self.encoder(jnp.concatenate([observation_features(obs, self.config),
                                          trajectory_features(traj, self.config)]))
        mean, raw = jnp.split(h, 2)
        return mean, jax.nn.softplus(raw) + 1e-4

    def decode(self, z, obs):
        """(p (2m,), lam (2n,)) for latent z and observation obs."""
        raw = self.decoder(jnp.concatenate([z, observation_features(obs, self.config)]))
        return split_outputs(raw, self.config)


class BehaviourMLP(eqx.Module):
    """obs -> (p, lam); at inference p is the mean of a Gaussian with fixed diagonal std."""

    config: ModelConfig = eqx.field(static=True)
    net: MLP

    def __init__(self, config: ModelConfig = ModelConfig(), *, key):
        self.config = config
        self.net = MLP(config.observation_size, config.num_outputs, config.hidden, config.depth, key=key)

    def __call__(self, obs):
        return split_outputs(self.net(observation_features(obs, self.config)), self.config)
