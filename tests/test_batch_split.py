"""project_batch split across the host CPU devices (one per core: diffproj/_xla.py).

The split only changes which core runs which samples, so its answers must be those of the
unsplit batch up to rounding (the per-shard programs are compiled for another batch size),
and jit, grad and vmap must compose with it."""

from __future__ import annotations

import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffproj import _xla
from diffproj.behaviour import default_grid
from diffproj.config import ProjectionConfig
from diffproj.projection import ProjectionSolver, _host_shards, project_batch
from diffproj.qp import BehaviouralQP
from diffproj.scene_json import builtin_scenes
from diffproj.tolerances import tolerances_for

needs_devices = pytest.mark.skipif(len(jax.devices()) < 2 or jax.devices()[0].platform != "cpu",
                                   reason="one host device (a 1-core machine or DIFFPROJ_CPU_DEVICES=1)")


def _inputs(batch, dtype):
    spec = next(s for s in builtin_scenes() if s.name == "four-lane-dense")
    grid = default_grid(spec.scene, batch)
    p = jnp.asarray(np.resize(grid, (batch, grid.shape[1])), dtype)
    scene = spec.scene.astype(dtype)
    return BehaviouralQP().solve(p, scene.ego), scene


def _both(batch, dtype, iterations, fn=lambda s, x, sc: project_batch(s, x, sc)):
    xi, scene = _inputs(batch, dtype)
    out = []
    for split in (False, True):
        solver = ProjectionSolver(ProjectionConfig().updated(iterations=iterations, shard_batch=split))
        out.append(jax.jit(lambda x, sc: fn(solver, x, sc))(xi, scene))
    return out


def test_the_host_has_the_device_count_diffproj_asked_for():
    flags = os.environ.get("XLA_FLAGS", "").split()
    counts = [f.split("=")[1] for f in flags if f.startswith("--xla_force_host_platform_device_count=")]
    assert counts, "diffproj's import should have asked XLA for one host device per core"
    assert len(jax.devices("cpu")) == int(counts[-1])


@needs_devices
def test_split_matches_unsplit_float64_with_padding(x64):
    batch = 2 * len(jax.devices()) + 1  # not a multiple: the last sample is repeated as padding
    assert _host_shards(batch) == len(jax.devices())
    unsplit, split = _both(batch, jnp.float64, 40)
    for a, b in zip(jax.tree_util.tree_leaves(unsplit), jax.tree_util.tree_leaves(split)):
        assert a.shape == b.shape and a.dtype == b.dtype
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-9, atol=1e-9)


@needs_devices
def test_split_output_lives_on_every_device_and_keeps_float32():
    xi, scene = _inputs(64, jnp.float32)
    out = project_batch(ProjectionSolver(ProjectionConfig().updated(iterations=5)), xi, scene)
    assert out.xi.dtype == jnp.float32 and out.xi.shape == xi.shape
    assert len(out.xi.sharding.device_set) == len(jax.devices())
    alone = project_batch(ProjectionSolver(ProjectionConfig().updated(iterations=5, shard_batch=False)), xi, scene)
    assert len(alone.xi.sharding.device_set) == 1
    # float32 rounding, amplified by the iterations (the eager unsplit run is not fused)
    tol = tolerances_for(jnp.float32).projection_dtype_agreement
    np.testing.assert_allclose(np.asarray(out.xi), np.asarray(alone.xi), rtol=tol, atol=tol)


@needs_devices
def test_grad_and_vmap_through_the_split(x64):
    def loss(solver, x, sc):
        return jnp.sum(project_batch(solver, x, sc).xi ** 2)

    grads = _both(6, jnp.float64, 8, lambda s, x, sc: jax.grad(loss, argnums=1)(s, x, sc))
    np.testing.assert_allclose(np.asarray(grads[1]), np.asarray(grads[0]), rtol=1e-8)
    assert np.all(np.isfinite(np.asarray(grads[1])))
    nested = _both(8, jnp.float64, 8, lambda s, x, sc: jax.vmap(lambda xx: project_batch(s, xx, sc).xi)(
        x.reshape(2, 4, -1)))
    np.testing.assert_allclose(np.asarray(nested[1]), np.asarray(nested[0]), rtol=1e-9, atol=1e-9)


def test_small_batches_are_not_split():
    assert _host_shards(1) == 1
    assert _host_shards(2 * len(jax.devices()) - 1) == 1


def test_shard_batch_must_be_a_bool():
    with pytest.raises(ValueError, match="ExecutionConfig.shard_batch"):
        ProjectionConfig().updated(shard_batch="yes")


def test_device_count_override(monkeypatch):
    monkeypatch.setenv("DIFFPROJ_CPU_DEVICES", "3")
    assert _xla.cpu_device_count() == 3
    assert "--xla_force_host_platform_device_count=3" in _xla.cpu_flags()
    for bad in ("0", "two"):
        monkeypatch.setenv("DIFFPROJ_CPU_DEVICES", bad)
        with pytest.raises(ValueError, match="DIFFPROJ_CPU_DEVICES"):
            _xla.cpu_device_count()


def test_three_devices_in_a_fresh_process():
    """Independent of this machine's cores: three host devices, a batch of 7 (padded to 9)."""
    code = (
        "import diffproj; diffproj.configure_cpu()\n"
        "import jax, jax.numpy as jnp, numpy as np\n"
        "from diffproj.config import ProjectionConfig\n"
        "from diffproj.projection import ProjectionSolver, project_batch, _host_shards\n"
        "from diffproj.tolerances import tolerances_for\n"
        "from tests.test_batch_split import _inputs\n"
        "assert len(jax.devices()) == 3 and _host_shards(7) == 3\n"
        "xi, sc = _inputs(7, jnp.float32)\n"
        "a = [project_batch(ProjectionSolver(ProjectionConfig().updated(iterations=10, shard_batch=s)), xi, sc).xi for s in (False, True)]\n"
        "assert len(a[1].sharding.device_set) == 3\n"
        "tol = tolerances_for(jnp.float32).projection_dtype_agreement\n"
        "np.testing.assert_allclose(np.asarray(a[1]), np.asarray(a[0]), rtol=tol, atol=tol)\n"
        "print('ok')\n"
    )
    env = dict(os.environ, DIFFPROJ_CPU_DEVICES="3", XLA_FLAGS="")
    env.pop("DIFFPROJ_KEEP_XLA_FLAGS", None)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    done = subprocess.run([sys.executable, "-c", code], env=env, cwd=root, capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip().endswith("ok")
