"""``diffproj collect``: expert demonstrations from the CEM planner driving highway-env.

Every planning step of every episode becomes one row: the observation, neighbour mask, the
expert's chosen trajectory (num x then num y, m, ego-relative), its behavioural input and
multipliers, the scene arrays, the residual, the episode seed and the step (shapes:
``data.dataset_fields`` of the planner configuration). One shard per episode
(``lanes{L}-d{D}-seed{S}.npz``); finished shards are skipped on a re-run.

A re-run checks every shard against the manifest (size and SHA-256): a missing, truncated
or foreign shard is named on stderr and collected again. A collection holds one lock per
road and density in the output directory (``.lock-lanes{L}-d{D}``, ``io.RunLock``): two
collections of the same road and density into one directory cannot run at once (the
second stops, naming the first), while collections of different roads or densities can
share the directory (the manifest has its own lock).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..io import OutputPathError, RunLock, run_directory
from ..jobs import pending, run_jobs
from ..planner import positions
from ..planners.cem import CEMConfig, CEMPlanner
from ..sim.episode import run_episode
from ..sim.settings import BenchSettings, planner_config
from .data import DatasetError, dataset_fields, read_manifest, shard_problems, write_shard
from .observation import to_observation


def cell_name(lanes: int, density: float) -> str:
    return f"lanes{int(lanes)}-d{float(density):.2f}"


def shard_name(lanes: int, density: float, seed: int) -> str:
    return f"{cell_name(lanes, density)}-seed{int(seed)}.npz"


ROW_FIELDS = ("observation", "mask", "expert", "behaviour", "multipliers", "ego", "lanes", "obstacles", "v_des",
              "residual", "seed", "step")


def collect_episode(lanes: int, density: float, seed: int, settings: BenchSettings, cem: CEMConfig,
                    planner: CEMPlanner | None = None) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """(rows, episode record) of one CEM-driven episode; a pure function of its arguments."""
    planner = planner or CEMPlanner(planner_config(settings, lanes, density), settings.planner_batch,
                                    dtype=settings.dtype, cem=cem, sampler=settings.sampler)
    rows: dict[str, list] = {k: [] for k in ROW_FIELDS}
    fields = dataset_fields(planner.config)

    def record(env, observed, plan, command):
        if plan is None:
            return
        scene = observed.scene
        obs, mask = to_observation(scene, planner.config.projection.problem.max_obstacles)
        xy = np.asarray(positions(plan.xi, planner.config.basis))
        values = {"observation": obs, "mask": mask, "expert": np.concatenate([xy[:, 0], xy[:, 1]]),
                  "behaviour": plan.info["behaviour"], "multipliers": plan.info["multipliers"],
                  "ego": scene.ego, "lanes": scene.lanes, "obstacles": scene.obstacles, "v_des": scene.v_des,
                  "residual": plan.residual, "seed": seed, "step": len(rows["step"])}
        for k, v in values.items():
            rows[k].append(v)

    episode = run_episode(planner, settings.sim(lanes, density), seed, on_step=record)
    arrays = {k: (np.asarray(v, dtype=fields[k][1]) if v else np.zeros((0,) + fields[k][0], fields[k][1]))
              for k, v in rows.items()}
    return arrays, episode


def collect(out: str | Path, settings: BenchSettings, *, lanes: Sequence[int], densities: Sequence[float],
            episodes: int, seed: int, cem: CEMConfig = CEMConfig(), progress: bool = True,
            ray_address: str | None = None, max_retries: int = 2) -> list[dict[str, Any]]:
    """Run the missing episodes and write their shards; returns the new manifest entries.
    With ``ray_address`` each episode is a Ray task and shards are written as tasks finish."""
    try:
        out = run_directory(out)
    except OutputPathError as exc:
        raise DatasetError(str(exc)) from None
    locks: list[RunLock] = []
    try:
        for cell in sorted({cell_name(l, d) for l in lanes for d in densities}):
            locks.append(RunLock(out, f".lock-{cell}").acquire())
        return _collect_locked(out, settings, lanes=lanes, densities=densities, episodes=episodes, seed=seed,
                               cem=cem, progress=progress, ray_address=ray_address, max_retries=max_retries)
    finally:
        for lock in reversed(locks):
            lock.release()


def _collect_locked(out: Path, settings: BenchSettings, *, lanes, densities, episodes, seed, cem, progress,
                    ray_address, max_retries) -> list[dict[str, Any]]:
    from tqdm import tqdm

    recipe = {"settings": settings.to_dict(), "cem": cem.to_dict(), "planner": "cem"}
    manifest = read_manifest(out)
    if manifest["recipe"] is not None and manifest["recipe"] != recipe:
        raise DatasetError(f"{out} holds data collected with another recipe (settings or CEM): "
                           f"{manifest['recipe']}; use another --out")
    jobs = [(l, d, seed + i) for l in lanes for d in densities for i in range(episodes)]
    wanted = {shard_name(*j) for j in jobs}
    listed = {s["file"] for s in manifest["shards"]}
    bad = shard_problems(out)
    for name, problem in sorted(bad.items()):
        again = "collecting it again" if name in wanted else "not part of this run: left as it is"
        print(f"warning: shard {out / name}: {problem}; {again}", file=sys.stderr)
    for name in sorted(wanted - listed):
        if (out / name).exists():
            print(f"warning: shard {out / name} is not listed in {out / 'manifest.json'} (a foreign file); "
                  "collecting it again", file=sys.stderr)
    done = listed - set(bad)
    todo = pending(jobs, done, key=lambda j: shard_name(*j), where=str(out))
    planners: dict[tuple, CEMPlanner] = {}

    def local(l, d, s, settings, cem):
        if (l, d) not in planners:
            planners[(l, d)] = CEMPlanner(planner_config(settings, l, d), settings.planner_batch,
                                          dtype=settings.dtype, cem=cem, sampler=settings.sampler)
        return collect_episode(l, d, s, settings, cem, planners[(l, d)])

    source = ((item[:3], result) for item, result in
              run_jobs([(l, d, s, settings, cem) for l, d, s in todo], local, remote=collect_episode,
                       ray_address=ray_address, dtype=settings.dtype, max_retries=max_retries))
    entries = []
    for (l, d, s), (rows, episode) in tqdm(source, total=len(todo), desc="collect", unit="episode",
                                           file=sys.stderr, disable=not progress):
        entry = write_shard(out, shard_name(l, d, s), rows, episode_seed=s, recipe=recipe,
                            fields=dataset_fields(planner_config(settings, l, d)),
                            extra={"lanes": int(l), "density": float(d), "collided": bool(episode["collided"]),
                                   "mean_speed": episode["mean_speed"]})
        entries.append(entry)
    return entries
