"""The timing helper every benchmark here uses: wall-clock seconds of calls that are blocked
until JAX has finished (``jax.block_until_ready``), so asynchronous dispatch is not measured
as done. Run a benchmark as ``python benchmarks/NAME.py``; this file sits beside it."""

from __future__ import annotations

import statistics
import time
from typing import Any, Callable


def time_calls(fn: Callable[..., Any], *args: Any, repeats: int, setup: Callable[[], Any] | None = None) -> list[float]:
    """Seconds of each of ``repeats`` calls ``fn(*args)``, each blocked until its outputs are
    ready; ``setup()`` runs before each call, outside the timed span."""
    import jax

    times = []
    for _ in range(repeats):
        if setup is not None:
            setup()
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return times


def time_once(fn: Callable[..., Any], *args: Any) -> tuple[Any, float]:
    """(output, seconds) of one call blocked until ready: a first call (compile included) or
    one compilation (``fn`` = ``jitted.lower(...).compile``)."""
    import jax

    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return out, time.perf_counter() - t0


def summary_ms(times: list[float]) -> dict[str, float]:
    """{"median_ms", "min_ms", "calls"} of a list of seconds."""
    return {"median_ms": 1e3 * statistics.median(times), "min_ms": 1e3 * min(times), "calls": len(times)}
