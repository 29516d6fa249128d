"""``diffproj collect``: expert demonstrations from the CEM planner driving highway-env.

Every planning step of every episode becomes one row: the observation, neighbour mask, the
expert's chosen trajectory (num x then num y, m, ego-relative), its behavioural input and
multipliers, the scene arrays, the residual, the episode seed and the step (shapes:
``data.dataset_fields`` of the planner configuration). One shard per episode
(``lanes{L}-d{D}-seed{S}.npz``); finished shards are skipped on a re-run.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..jobs import pending, run_jobs
from ..planner import positions
from ..planners.cem import CEMConfig, CEMPlanner
from ..sim.episode import run_episode
from ..sim.settings import BenchSettings, planner_config
from .data import dataset_fields, finished_shards, write_shard
from .observation import to_observation


def shard_name(lanes: int, density: float, seed: int) -> str:
    return f"lanes{int(lanes)}-d{float(density):.2f}-seed{int(seed)}.npz"


ROW_FIELDS = ("observation", "mask", "expert", "behaviour", "multipliers", "ego", "lanes", "obstacles", "v_des",
              "residual", "seed", "step")


def collect_episode(lanes: int, density: float, seed: int, settings: BenchSettings, cem: CEMConfig,
                    planner: CEMPlanner | None = None) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """(rows, episode record) of one CEM-driven episode; a pure function of its arguments."""
    planner = planner or CEMPlanner(planner_config(settings, lanes, density), settings.planner_batch,
                                    dtype=settings.dtype, cem=cem)
    rows: dict[str, list] = {k: [] for k in ROW_FIELDS}
    fields = dataset_fields(planner.config)

    def record(env, observed, plan, command):
        if plan is None:
            return
        scene = observed.scene
        obs, mask = to_observation(scene, planner.config.projection.max_obstacles)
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
    from tqdm import tqdm

    recipe = {"settings": settings.to_dict(), "cem": cem.to_dict(), "planner": "cem"}
    done = finished_shards(out)
    jobs = [(l, d, seed + i) for l in lanes for d in densities for i in range(episodes)]
    todo = pending(jobs, done, key=lambda j: shard_name(*j), where=str(out))
    planners: dict[tuple, CEMPlanner] = {}

    def local(l, d, s, settings, cem):
        if (l, d) not in planners:
            planners[(l, d)] = CEMPlanner(planner_config(settings, l, d), settings.planner_batch,
                                          dtype=settings.dtype, cem=cem)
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
