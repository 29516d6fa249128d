"""``diffproj bench``: episodes for every planner x road x density x seed, resumable.

Episode i of a run with ``--seed S`` resets highway-env with seed S + i, for every planner,
so all planners meet the same traffic configurations. Records go to ``DIR/episodes.jsonl``
as each episode ends (``records.append_record``); ``DIR/run.json`` holds the settings, and a
re-run with the same settings skips the episodes already recorded. Summaries are rewritten
atomically after every episode.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any, Callable, Iterable, NamedTuple, Sequence

from ..io import atomic_write_json
from ..jobs import pending, run_jobs
from ..sim.settings import BenchSettings, planner_config
from .records import append_record, read_records
from .summary import summarise, write_summary


class Job(NamedTuple):
    planner: str
    lanes: int
    density: float
    seed: int

    @property
    def key(self) -> tuple:
        return (self.planner, int(self.lanes), float(self.density), int(self.seed))


def jobs_for(planners: Sequence[str], lanes: Sequence[int], densities: Sequence[float], episodes: int,
             seed: int) -> list[Job]:
    """Every (planner, lanes, density, seed) combination, seeds seed .. seed + episodes - 1."""
    return [Job(p, int(l), float(d), int(seed) + i) for l in lanes for d in densities for p in planners
            for i in range(episodes)]


def build_planner(name: str, settings: BenchSettings, lanes: int, density: float):
    """Planner ``name`` for one road, compiled; learned planners get the shipped weights."""
    from ..planners import LEARNED_NAMES, make_planner

    model = None
    if name in LEARNED_NAMES:
        from ..learn.weights import load_planner_model

        model = load_planner_model(name)
    planner = make_planner(name, planner_config(settings, lanes, density, history=False), settings.planner_batch,
                           mppi_iterations=settings.preset.mppi_iterations, dtype=settings.dtype, model=model)
    planner.warm_up()  # compile now, so that planning times are not dominated by it
    return planner


def run_job(job: Job, settings: BenchSettings, planner=None) -> dict[str, Any]:
    """One episode's record; pure in (job, settings) apart from its ``timing`` entry."""
    from ..sim.episode import run_episode

    planner = planner or build_planner(job.planner, settings, job.lanes, job.density)
    record = run_episode(planner, settings.sim(job.lanes, job.density), job.seed)
    return {"planner": job.planner, "lanes": job.lanes, "density": job.density, "preset": settings.preset.name,
            "traffic": settings.traffic, "settings_id": settings.fingerprint(),
            "planner_settings": planner.describe()} | record


def check_run_file(out: Path, settings: BenchSettings) -> None:
    """Write ``run.json``, or refuse when ``out`` holds results made with other settings."""
    run_file = out / "run.json"
    mine = settings.to_dict() | {"settings_id": settings.fingerprint()}
    if run_file.exists():
        theirs = json.loads(run_file.read_text())
        if theirs.get("settings_id") != mine["settings_id"]:
            raise ValueError(f"{out} holds results made with other settings (preset/batch/iterations/"
                             f"traffic/duration/dtype): {json.dumps(theirs, sort_keys=True)}; "
                             "use another --out directory")
        return
    atomic_write_json(run_file, mine)


def _local_runner(settings: BenchSettings, executor: Callable | None) -> Callable:
    """``run(job, settings)`` for this process, reusing one planner per (name, road, density)."""
    planners: dict[tuple, Any] = {}

    def run(job: tuple, job_settings: BenchSettings) -> dict[str, Any]:
        job = Job(*job)
        if executor is not None:
            return executor(job, job_settings)
        cache_key = (job.planner, job.lanes, job.density)
        if cache_key not in planners:
            planners[cache_key] = build_planner(job.planner, job_settings, job.lanes, job.density)
        return run_job(job, job_settings, planners[cache_key])

    return run


def _run_job_task(job: tuple, settings: BenchSettings) -> dict[str, Any]:
    """What a Ray worker runs: one episode, exactly as ``run_job`` runs it locally."""
    return run_job(Job(*job), settings)


def run_bench(jobs: Iterable[Job], settings: BenchSettings, out: str | Path, *, progress: bool = True,
              executor: Callable | None = None, ray_address: str | None = None,
              max_retries: int = 2) -> list[dict[str, Any]]:
    """Run the jobs not yet recorded in ``out``; returns all records for these jobs.

    Locally the episodes run in order in this process (``executor(job, settings)`` replaces
    ``run_job`` when given); with ``ray_address`` each episode is a Ray task and records are
    appended in the order the tasks finish (``diffproj.jobs.run_jobs``).
    """
    from tqdm import tqdm

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    check_run_file(out, settings)
    path = out / "episodes.jsonl"
    records = read_records(path, repair=True)
    done = {Job(r["planner"], r["lanes"], r["density"], r["seed"]).key for r in records}
    jobs = list(jobs)
    todo = pending(jobs, done, key=lambda j: j.key, where=str(path))
    retries: list = []
    source = ((Job(*item[0]), record) for item, record in
              run_jobs([(tuple(j), settings) for j in todo], _local_runner(settings, executor),
                       remote=_run_job_task, ray_address=ray_address, dtype=settings.dtype,
                       max_retries=max_retries, retries_out=retries))
    bar = tqdm(total=len(todo), desc="bench", unit="episode", file=sys.stderr, disable=not progress)
    collisions = 0
    try:
        for job, record in source:
            append_record(path, record)
            records.append(record)
            collisions += int(record["collided"])
            write_summary(out, summarise(records))
            bar.set_postfix_str(f"{job.planner} lanes={job.lanes} d={job.density} seed={job.seed} "
                                f"collisions={collisions}")
            bar.update(1)
    finally:
        bar.close()
    if retries:
        print(f"{len(retries)} task(s) were retried after a lost worker: "
              + ", ".join(f"{item[0]} (attempt {a}, {err})" for item, a, err in retries), file=sys.stderr)
    wanted = {j.key for j in jobs}
    return [r for r in records if Job(r["planner"], r["lanes"], r["density"], r["seed"]).key in wanted]
