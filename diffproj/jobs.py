"""The resumable job loop of ``diffproj bench`` and ``diffproj collect``, local or on Ray.

A run is a list of jobs (one episode each). ``pending`` drops the jobs whose results are
already on disk; ``run_jobs`` runs the rest, one after another in this process or as Ray
tasks, and yields ``(item, result)`` pairs for the caller to write (the driver does all the
writing, so resume and interruption behave the same either way).

``ray_imap(fn, items, address)`` runs ``fn(*item)`` as Ray tasks and yields ``(item, result)``
as tasks finish; the driver does all the writing (the same atomic appends as a local run), so
resume and interruption behave the same. A task whose worker dies (or whose node goes away)
is resubmitted up to ``max_retries`` times, and each retry is reported on stderr; an exception
raised by ``fn`` itself is not retried and stops the run, as it would locally. Ray is an
optional dependency: ``pip install 'diffproj[ray]'``.
"""

from __future__ import annotations

import sys
from typing import Any, Callable, Hashable, Iterable, Iterator, Sequence

RAY_MISSING = ("--ray needs the optional Ray dependency, which is not installed: "
               "pip install 'diffproj[ray]' (or pip install 'ray[default]>=2.60,<2.61')")


class RayUnavailableError(RuntimeError):
    """--ray cannot be used: Ray is not installed, or the cluster cannot be reached (bad input: exit 2)."""


class TaskLostError(RuntimeError):
    """A Ray task whose worker died more often than --max-retries allows."""


def require_ray():
    try:
        import ray
    except ImportError:
        raise RayUnavailableError(RAY_MISSING) from None
    return ray


def connect(address: str, *, num_cpus: int | None = None):
    """Connect to ``address``: 'local' starts a private local cluster, 'auto' finds a running
    one, anything else is a cluster address (ray://host:10001 or host:6379)."""
    ray = require_ray()
    if ray.is_initialized():
        return ray
    kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False,
                              "configure_logging": False}
    try:
        if address == "local":
            ray.init(num_cpus=num_cpus, **kwargs)
        else:
            ray.init(address=address, **kwargs)
    except (ConnectionError, ValueError, TimeoutError) as exc:
        raise RayUnavailableError(f"--ray {address!r}: cannot connect to a Ray cluster there "
                                  f"({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})") from None
    return ray


def _system_failure(ray, exc: BaseException) -> bool:
    ex = ray.exceptions
    kinds = tuple(k for k in (getattr(ex, "WorkerCrashedError", None), getattr(ex, "NodeDiedError", None),
                              getattr(ex, "ObjectLostError", None), getattr(ex, "OwnerDiedError", None),
                              getattr(ex, "LocalRayletDiedError", None)) if k is not None)
    return isinstance(exc, kinds)


def ray_imap(fn: Callable, items: Sequence[tuple], address: str, *, max_retries: int = 2,
             num_cpus_per_task: float = 1.0, retries_out: list | None = None) -> Iterator[tuple[tuple, Any]]:
    """Yield (item, fn(*item)) in completion order. ``retries_out`` collects (item, attempt, error)."""
    ray = connect(address)
    remote = ray.remote(num_cpus=num_cpus_per_task, max_retries=0)(fn)
    pending: dict[Any, tuple[tuple, int]] = {}
    for item in items:
        pending[remote.remote(*item)] = (item, 0)
    try:
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            ref = done[0]
            item, attempt = pending.pop(ref)
            try:
                result = ray.get(ref)
            except Exception as exc:  # noqa: BLE001 - sorted into system failures and errors below
                cause = getattr(exc, "cause", None) or exc
                if _system_failure(ray, exc) and attempt < max_retries:
                    print(f"warning: task {item} lost ({type(exc).__name__}); retry {attempt + 1} of "
                          f"{max_retries}", file=sys.stderr)
                    if retries_out is not None:
                        retries_out.append((item, attempt + 1, type(exc).__name__))
                    pending[remote.remote(*item)] = (item, attempt + 1)
                    continue
                if _system_failure(ray, exc):
                    raise TaskLostError(f"task {item} failed {attempt + 1} times (worker lost); giving up") from exc
                raise cause
            yield item, result
    finally:
        for ref in pending:
            ray.cancel(ref, force=True)


def worker_dtype(dtype: str) -> None:
    """In a Ray worker: enable float64 when the run asked for it (a fresh process starts
    with JAX's float32 default, the driver's setting does not travel)."""
    import jax

    jax.config.update("jax_enable_x64", dtype == "float64")


def pending(jobs: Sequence, done: set, *, key: Callable[[Any], Hashable] = lambda job: job,
            where: str = "") -> list:
    """The jobs whose ``key`` is not in ``done``, in order; says on stderr how many were skipped."""
    todo = [job for job in jobs if key(job) not in done]
    if len(todo) < len(jobs):
        print(f"resuming: {len(jobs) - len(todo)} of {len(jobs)} episodes already in {where}", file=sys.stderr)
    return todo


def _in_worker(fn: Callable, dtype: str, *args):
    """What a Ray task runs: ``fn(*args)`` after setting the run's dtype in the worker."""
    worker_dtype(dtype)
    return fn(*args)


def run_jobs(items: Iterable[tuple], local: Callable, *, remote: Callable | None = None,
             ray_address: str | None = None, dtype: str = "float32", max_retries: int = 2,
             retries_out: list | None = None) -> Iterator[tuple[tuple, Any]]:
    """Yield ``(item, result)`` for every argument tuple in ``items``.

    Without ``ray_address``: ``local(*item)`` in order, in this process (``local`` may keep
    state, e.g. a planner per road), each call under ``dtype`` (JAX's x64 mode switched for the
    call and restored after it), so that a run gives the same records whatever mode the
    process was in. With it: ``remote(*item)`` as one Ray task per item, in
    the order the tasks finish, each worker switched to ``dtype`` first; ``remote`` must be a
    module-level function (Ray pickles it by reference) and returns what ``local`` would.
    Lost workers are retried up to ``max_retries`` times (``ray_imap``).
    """
    items = list(items)
    if ray_address is None or not items:
        import jax

        for item in items:
            # the run's dtype, whatever x64 mode this process was left in (as in a worker)
            with jax.enable_x64(dtype == "float64"):
                result = local(*item)
            yield item, result
        return
    if remote is None:
        raise ValueError("run_jobs on Ray needs a module-level remote function")
    wrapped = [(remote, dtype) + tuple(item) for item in items]
    lost: list = []
    try:
        for full, result in ray_imap(_in_worker, wrapped, ray_address, max_retries=max_retries, retries_out=lost):
            yield tuple(full[2:]), result
    finally:
        if retries_out is not None:
            retries_out.extend((tuple(full[2:]), attempt, error) for full, attempt, error in lost)
