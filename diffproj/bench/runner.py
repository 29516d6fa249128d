"""``diffproj bench``: episodes for every planner x road x density x seed, resumable.

Episode i of a run with ``--seed S`` resets highway-env with seed S + i, for every planner,
so all planners meet the same traffic configurations. Records go to ``DIR/episodes.jsonl``
as each episode ends (``records.append_record``); ``DIR/run.json`` holds the settings and the
seeds recorded so far, and a re-run with the same settings skips the episodes already
recorded.

A directory holds one run's results, never a mix and never the same episode twice:
  * a run holds ``DIR/.lock`` (``io.RunLock``) while it works, so a second run into the same
    directory stops at once, naming the holder;
  * a record whose settings id is not run.json's, records without a run.json, and a record
    whose seed lies outside run.json's seed range are refused (``RunDirectoryError``);
  * the summaries are rebuilt from the records on every run, before and after each
    episode, so a damaged summary file is replaced.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any, Callable, Iterable, NamedTuple, Sequence

from ..io import OutputPathError, RunLock, atomic_write_json, run_directory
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
    """Planner ``name`` for one road, compiled; learned planners get ``settings.weights`` or the
    shipped weights."""
    from ..planners import LEARNED_NAMES, make_planner

    model = None
    if name in LEARNED_NAMES:
        from ..learn.weights import load_planner_model

        model = load_planner_model(name, settings.weights)
    planner = make_planner(name, planner_config(settings, lanes, density, history=False), settings.planner_batch,
                           mppi_iterations=settings.preset.mppi_iterations, dtype=settings.dtype, model=model,
                           sampler=settings.sampler,
                           grid_share=settings.grid_share if name in LEARNED_NAMES else 0.0,
                           shift_std=settings.shift_std if name in LEARNED_NAMES else (0.0, 0.0))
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


class RunDirectoryError(ValueError):
    """A bench directory whose contents cannot belong to this run (one line naming the file)."""


def _read_run_file(run_file: Path) -> dict[str, Any]:
    try:
        theirs = json.loads(run_file.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise RunDirectoryError(f"{run_file} is not valid JSON ({exc}); it should hold the settings of the "
                                f"results in {run_file.parent}: restore it, or use another --out") from None
    except OSError as exc:
        raise RunDirectoryError(f"{run_file} cannot be read ({exc.strerror})") from None
    seeds = theirs.get("seeds") if isinstance(theirs, dict) else None
    if not isinstance(theirs, dict) or not isinstance(theirs.get("settings_id"), str) or not (
            seeds is None or (isinstance(seeds, list) and len(seeds) == 2
                              and all(isinstance(v, int) and not isinstance(v, bool) for v in seeds))):
        raise RunDirectoryError(f"{run_file} is not a diffproj bench run file (expected an object with "
                                "'settings_id' and 'seeds' [first, last]): restore it, or use another --out")
    return theirs


def check_run_file(out: Path, settings: BenchSettings, seeds: Sequence[int] = (),
                   records: Sequence[dict[str, Any]] = (), *, host_devices: int | None = None) -> tuple[int, int] | None:
    """Check ``out/run.json`` and the ``records`` already in ``out`` against this run, then
    write run.json with the seed range widened to ``seeds``. Returns the new seed range.

    ``host_devices``: the JAX devices this process drives its episodes with (float32 answers
    depend on how a batch is split over them, ``diffproj._xla``), or None where unknown (Ray).
    run.json keeps the count of the run that started the directory; a run.json without one
    (an older directory, or one started through Ray) is not given one later.

    Refused (``RunDirectoryError``, one line): a run.json of other settings or of another
    device count; records without a run.json; a record of other settings than run.json's, or
    outside its seed range."""
    run_file = out / "run.json"
    mine = settings.to_dict() | {"settings_id": settings.fingerprint()}
    path = out / "episodes.jsonl"
    if run_file.exists():
        theirs = _read_run_file(run_file)
        if theirs["settings_id"] != mine["settings_id"]:
            raise RunDirectoryError(
                f"{out} holds results made with other settings (preset/batch/iterations/traffic/duration/dtype; "
                f"settings id {theirs['settings_id']}, this run's {mine['settings_id']}): "
                f"{json.dumps({k: v for k, v in theirs.items() if k != 'seeds'}, sort_keys=True)}; "
                "use another --out directory")
        theirs_devices = theirs.get("host_devices")
        if host_devices is not None and theirs_devices is not None and theirs_devices != host_devices:
            raise RunDirectoryError(
                f"{run_file}: its episodes were driven on {theirs_devices} JAX device(s), this run has {host_devices}; "
                f"float32 plans depend on the split, so the two would not mix (DIFFPROJ_CPU_DEVICES={theirs_devices} "
                "resumes it); or use another --out directory")
        if theirs_devices is not None:
            mine["host_devices"] = theirs_devices
        known = theirs.get("seeds")
    elif records:
        raise RunDirectoryError(f"{path} holds {len(records)} record(s) but {run_file} is missing, so their "
                                "settings cannot be checked: restore run.json, or use another --out")
    else:
        theirs, known = None, None
        if host_devices is not None:
            mine["host_devices"] = int(host_devices)
    for i, record in enumerate(records):
        where = f"{path}: record {i + 1}"
        missing = [k for k in ("planner", "lanes", "density", "seed") if k not in record]
        if not missing and (not isinstance(record["seed"], int) or isinstance(record["seed"], bool)):
            missing = ["seed (an integer)"]
        if missing:
            raise RunDirectoryError(f"{where} lacks field(s) {missing}: not a diffproj bench record")
        if record.get("settings_id") != mine["settings_id"]:
            raise RunDirectoryError(f"{where} ({record['planner']}, seed {record['seed']}) was made with settings "
                                    f"id {record.get('settings_id')}, not {mine['settings_id']} of {run_file}: "
                                    "the file mixes runs; use another --out")
        if known is not None and not known[0] <= int(record["seed"]) <= known[1]:
            raise RunDirectoryError(f"{where} ({record['planner']}) has seed {record['seed']}, outside the seeds "
                                    f"{known[0]}-{known[1]} of the runs recorded in {run_file}")
    span = [int(r["seed"]) for r in records] + [int(s) for s in seeds] + (list(known) if known else [])
    new = (min(span), max(span)) if span else None
    if theirs is None or (new is not None and list(new) != known):
        atomic_write_json(run_file, mine | ({"seeds": list(new)} if new is not None else {}))
    return new


def check_weights(path: Path, settings: BenchSettings, planners, records: Sequence[dict[str, Any]]) -> None:
    """Refuse (``RunDirectoryError``) to add episodes of a learned planner to ``path`` when its
    records there were made with another network than the one this run loads (the shipped
    weights were replaced since, for example)."""
    from ..learn.weights import load_planner_model
    from ..planners import LEARNED_NAMES

    for name in sorted(set(planners) & set(LEARNED_NAMES)):
        theirs = {r.get("planner_settings", {}).get("weights_sha256") for r in records if r["planner"] == name}
        if not theirs:
            continue
        mine = load_planner_model(name, settings.weights).meta.get("sha256", "")[:12]
        if theirs != {mine}:
            raise RunDirectoryError(f"{path} holds {name} episodes made with weights {sorted(map(str, theirs))}, "
                                    f"not with {mine} that this run loads: use another --out, or remove those "
                                    "records first")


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
    try:
        out = run_directory(out)
    except OutputPathError as exc:
        raise RunDirectoryError(str(exc)) from None
    with RunLock(out):
        return _run_bench_locked(list(jobs), settings, out, progress=progress, executor=executor,
                                 ray_address=ray_address, max_retries=max_retries)


def _run_bench_locked(jobs: list[Job], settings: BenchSettings, out: Path, *, progress: bool,
                      executor: Callable | None, ray_address: str | None, max_retries: int) -> list[dict[str, Any]]:
    from tqdm import tqdm

    path = out / "episodes.jsonl"
    records = read_records(path, repair=True)
    devices = None
    if ray_address is None:
        import jax

        devices = jax.device_count()
    check_run_file(out, settings, [j.seed for j in jobs], records, host_devices=devices)
    check_weights(path, settings, {j.planner for j in jobs}, records)
    write_summary(out, summarise(records))  # rebuilt from the records, whatever the file held
    done = {Job(r["planner"], r["lanes"], r["density"], r["seed"]).key for r in records}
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
