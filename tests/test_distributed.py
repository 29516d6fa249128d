"""Ray scale-out: the same records as a local run, lost workers retried, a clear message
when Ray is missing. A private 2-CPU local cluster is started for the module."""

from __future__ import annotations

import os
import sys

import pytest

from diffproj.bench.records import read_records, without_timing
from diffproj.bench.runner import jobs_for, run_bench
from diffproj.sim.settings import BenchSettings
from diffproj.sim.config import Preset, SimConfig

TINY = Preset(name="test", sim=SimConfig(duration=0.6, simulation_frequency=10, policy_frequency=5),
              batch=16, iterations=5, mppi_iterations=3, episodes=2)


def test_missing_ray_gives_an_install_hint(monkeypatch):
    from diffproj import jobs as distributed

    monkeypatch.setitem(sys.modules, "ray", None)  # makes `import ray` fail
    with pytest.raises(RuntimeError, match=r"pip install 'diffproj\[ray\]'"):
        distributed.require_ray()


def test_a_local_run_gives_its_dtype_s_records_whatever_mode_the_process_is_in(tmp_path):
    """A float32 collection in a process left in x64 mode (by an earlier float64 run) writes the
    shards of a fresh process, as a Ray worker does; before, the CEM expert's shards differed."""
    import jax

    from diffproj.learn.collect import collect
    from diffproj.learn.data import read_manifest
    from diffproj.planners.cem import CEMConfig

    settings = BenchSettings(preset=TINY)
    kwargs = dict(lanes=[4], densities=[1.5], episodes=1, seed=3, cem=CEMConfig(rounds=2, elites=4), progress=False)
    collect(tmp_path / "plain", settings, **kwargs)
    with jax.enable_x64(True):
        collect(tmp_path / "x64", settings, **kwargs)
        assert jax.config.jax_enable_x64  # the run restores the mode it found
    shards = [{s["file"]: s["sha256"] for s in read_manifest(tmp_path / d)["shards"]} for d in ("plain", "x64")]
    assert len(shards[0]) == 1 and shards[0] == shards[1]


@pytest.fixture(scope="module")
def ray_local():
    ray = pytest.importorskip("ray")
    from diffproj.jobs import connect

    connect("local", num_cpus=2)
    yield ray
    ray.shutdown()


def _sorted(records):
    return sorted(without_timing(records), key=lambda r: (r["planner"], r["seed"]))


@pytest.mark.slow  # 48 s on the 2-core VM; Ray against a local run is in the default run through collect
def test_ray_local_gives_the_records_of_a_local_run(ray_local, tmp_path):
    settings = BenchSettings(preset=TINY)
    jobs = jobs_for(["grid", "mppi"], [4], [2.0], 2, 7)
    local = run_bench(jobs, settings, tmp_path / "local", progress=False)
    remote = run_bench(jobs, settings, tmp_path / "ray", progress=False, ray_address="local")
    assert len(remote) == 4
    assert _sorted(local) == _sorted(remote)
    assert _sorted(read_records(tmp_path / "ray" / "episodes.jsonl")) == _sorted(local)
    # resume works the same way: nothing left to do
    again = run_bench(jobs, settings, tmp_path / "ray", progress=False, ray_address="local")
    assert _sorted(again) == _sorted(local)


def _dies_once(marker: str, value: int) -> int:
    if not os.path.exists(marker):
        open(marker, "w").close()
        os._exit(1)  # the worker process dies mid-task
    return value * 2


def test_a_lost_worker_costs_only_its_task_which_is_retried(ray_local, tmp_path):
    from diffproj.jobs import ray_imap

    retries: list = []
    items = [(str(tmp_path / "marker"), 21)]
    results = list(ray_imap(_dies_once, items, "local", max_retries=2, retries_out=retries))
    assert results == [(items[0], 42)]
    assert len(retries) == 1 and retries[0][1] == 1


def test_retries_are_bounded(ray_local, tmp_path):
    from diffproj.jobs import ray_imap

    def always_dies(x):
        os._exit(1)

    with pytest.raises(RuntimeError, match="failed 2 times"):
        list(ray_imap(always_dies, [(1,)], "local", max_retries=1))


def test_ray_local_collects_the_same_shards_as_a_local_run(ray_local, tmp_path):
    import numpy as np

    from diffproj.learn.collect import collect
    from diffproj.learn.data import load_dataset, read_manifest
    from diffproj.planners.cem import CEMConfig

    settings = BenchSettings(preset=TINY)
    kwargs = dict(lanes=[4], densities=[1.5], episodes=2, seed=3, cem=CEMConfig(rounds=2, elites=4), progress=False)
    collect(tmp_path / "local", settings, **kwargs)
    collect(tmp_path / "ray", settings, ray_address="local", **kwargs)
    a, b = load_dataset(tmp_path / "local"), load_dataset(tmp_path / "ray")
    order_a = {s["file"]: s["sha256"] for s in read_manifest(tmp_path / "local")["shards"]}
    order_b = {s["file"]: s["sha256"] for s in read_manifest(tmp_path / "ray")["shards"]}
    assert order_a == order_b  # byte-identical shards
    assert all(np.array_equal(np.sort(a[k], axis=0), np.sort(b[k], axis=0)) for k in ("seed", "step"))
