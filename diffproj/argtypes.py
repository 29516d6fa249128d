"""argparse value types and the size bounds shared by every command (``diffproj plan |
bench | collect | train | render`` and ``python -m reference.compare``): each rejects a bad
value with one message that names the expected range.

The bounds, and where they come from
------------------------------------
* **Memory.** A command refuses a run whose projection state would need more than
  ``MEMORY_CAP_BYTES`` (4 GiB). The state of one behavioural input is about
  ``STATE_FLOATS_PER_INPUT`` floats: the ADMM duals and their temporaries, 8 arrays of
  (2 K + 6) x num floats over the K = 10 obstacle slots, the velocity / acceleration / lane
  rows and the num = 100 trajectory samples, i.e. 8 x 26 x 100 = 20,800 floats. With the
  per-iterate history (``ExecutionConfig.history``, ``plan`` and ``reference.compare``) each
  input adds 4 x (N + 1) floats (the four residual norms of every iterate) for N iterations.
  ``projection_memory_bytes`` is that estimate; ``memory_problem`` checks it for the dtype.
* **--batch, --samples, --batch-size** (inputs per projection): at most ``MAX_BATCH`` =
  4 GiB / (20,800 x 4 bytes) = 51,622, the cap in float32 at one iteration without
  history; float64, history and the iteration count lower it (``memory_problem``). At that
  size the largest array has 51,622 x 100 x 10 = 5.2e7 elements, well inside int32 indexing.
* **--iterations, --unroll, --detached**: at most ``MAX_ITERATIONS`` = (2^31 - 1) // 3 = 715,827,882.
  The iteration counter is an int32 on the device, and ``ProjectionSolver.solve`` counts up
  to 3 x the configured iterations. With history the memory check lowers it further.
* **--episodes**: at most ``MAX_EPISODES`` = 10,000 per planner, road and density. ``bench``
  keeps every record of its directory in memory to rebuild the summaries: measured 19.3 kB
  per record for the cpu preset's 15 s episodes at 5 Hz (63 steps on average, about 300
  bytes per step), so a 50 s episode at 25 Hz (1250 steps, the paper preset) takes about
  0.38 MB, and 10,000 of them about 3.8 GB, just under the cap. Episode i uses seed
  SEED + i, and seeds are unsigned 32-bit (NumPy's and highway-env's range), so
  SEED + episodes - 1 must stay below 2^32 (``seed_problem``).
* **--steps** (training): at most 2^31 - 1, optax's int32 step counter.
* **--max-retries**: 0 to ``MAX_RETRIES`` = 100 resubmissions of a lost Ray task.
"""

from __future__ import annotations

import argparse
from typing import Callable

import numpy as np

#: refuse a run whose projection state would need more than this (bytes, estimated)
MEMORY_CAP_BYTES = 4 * 1024**3
#: floats of projection state per behavioural input, independent of the iteration count
#: (8 arrays of (2 K + 6) x num floats; K = 10 slots, num = 100 samples; see above)
STATE_ARRAYS = 8
DEFAULT_SLOTS = 10
DEFAULT_SAMPLES = 100
#: residual norms recorded per iterate and input when the history is kept
HISTORY_FLOATS_PER_ITERATE = 4

MAX_BATCH = MEMORY_CAP_BYTES // (STATE_ARRAYS * (2 * DEFAULT_SLOTS + 6) * DEFAULT_SAMPLES * 4)  # 51,622
MAX_ITERATIONS = (2**31 - 1) // 3  # 715,827,882
MAX_EPISODES = 10_000
MAX_STEPS = 2**31 - 1
MAX_RETRIES = 100
SEED_LIMIT = 2**32  # seeds are in [0, 2^32 - 1]


def projection_memory_bytes(batch: int, dtype: str = "float32", *, iterations: int = 0, history: bool = False,
                            max_obstacles: int = DEFAULT_SLOTS, num_samples: int = DEFAULT_SAMPLES) -> int:
    """Estimated peak bytes of the projection state for ``batch`` inputs (module docstring)."""
    per_input = STATE_ARRAYS * (2 * max_obstacles + 6) * num_samples
    if history:
        per_input += HISTORY_FLOATS_PER_ITERATE * (int(iterations) + 1)
    return int(batch) * per_input * np.dtype(dtype).itemsize


def max_inputs(dtype: str = "float32", *, iterations: int = 0, history: bool = False,
               max_obstacles: int = DEFAULT_SLOTS, num_samples: int = DEFAULT_SAMPLES) -> int:
    """The largest batch within ``MEMORY_CAP_BYTES`` for these sizes."""
    one = projection_memory_bytes(1, dtype, iterations=iterations, history=history, max_obstacles=max_obstacles,
                                  num_samples=num_samples)
    return MEMORY_CAP_BYTES // one


def memory_problem(batch: int, dtype: str, *, what: str, iterations: int = 0, history: bool = False,
                   max_obstacles: int = DEFAULT_SLOTS, num_samples: int = DEFAULT_SAMPLES) -> str | None:
    """None when ``batch`` inputs fit the cap, else one line naming ``what`` (e.g. '--batch
    300000'), the estimate, the cap and the largest batch that fits."""
    kwargs = dict(iterations=iterations, history=history, max_obstacles=max_obstacles, num_samples=num_samples)
    need = projection_memory_bytes(batch, dtype, **kwargs)
    if need <= MEMORY_CAP_BYTES:
        return None
    limit = max_inputs(dtype, **kwargs)
    at = f" at {iterations} iterations with history" if history else ""
    return (f"{what}: the projection would need about {need / 1024**3:.1f} GiB, more than the "
            f"{MEMORY_CAP_BYTES / 1024**3:.0f} GiB cap (at most {limit} inputs in {np.dtype(dtype).name}{at})")


def seed_problem(seed: int, episodes: int) -> str | None:
    """None when seeds SEED .. SEED + episodes - 1 are valid, else one line saying why."""
    last = int(seed) + int(episodes) - 1
    if last < SEED_LIMIT:
        return None
    return (f"--seed {seed} --episodes {episodes}: the last episode's seed {last} is beyond 2^32 - 1 "
            f"(episode i uses seed SEED + i)")


def int_in(low: int, high: int | None = None, *, why: str = "") -> Callable[[str], int]:
    """An integer in [low, high] (no upper end when ``high`` is None)."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if high is None and value < low:
            raise argparse.ArgumentTypeError(f"expected an integer >= {low}, got {value}")
        if high is not None and not low <= value <= high:
            raise argparse.ArgumentTypeError(f"expected an integer in [{low}, {high}]{why}, got {value}")
        return value
    return parse


def int_at_least(low: int) -> Callable[[str], int]:
    """An integer >= ``low``."""
    return int_in(low)


positive_int = int_at_least(1)
batch_int = int_in(1, MAX_BATCH, why=" (the 4 GiB memory cap in float32)")
iterations_int = int_in(1, MAX_ITERATIONS, why=" (int32 iteration counter)")
detached_int = int_in(0, MAX_ITERATIONS, why=" (int32 iteration counter)")
episodes_int = int_in(1, MAX_EPISODES, why=" (records kept in memory for the summary)")
steps_int = int_in(1, MAX_STEPS, why=" (int32 step counter)")
retries_int = int_in(0, MAX_RETRIES)
