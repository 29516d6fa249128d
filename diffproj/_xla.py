"""XLA CPU settings that make the projection faster, asked for before JAX starts its backend.

Measured on the 2-core development machine (batch 1000, 50 iterations, float32): the
XNNPACK/YNNPACK fusions that jaxlib 0.10 enables by default took 615 ms wall (848 ms CPU
over two threads); with them off, 328 ms on one thread. The flags are only added when the
installed jaxlib is the 0.10 series (an unknown XLA flag aborts the process), when no JAX
backend has started yet (XLA reads them once), and unless DIFFPROJ_KEEP_XLA_FLAGS is set.

``--xla_cpu_prefer_vector_width=512`` lets LLVM use 512-bit vectors where the CPU has them
(a preference, ignored elsewhere): the projection's obstacle pass is compute-bound, and on
the development machine (AVX-512) the projection at batch 1000 x 100 iterations, float32,
went from 347-358 ms to 300-331 ms in three alternated fresh-process pairs
(benchmarks/README.md).

``--xla_force_host_platform_device_count=<cores>`` gives JAX one CPU device per usable core
(``os.sched_getaffinity``; ``DIFFPROJ_CPU_DEVICES`` overrides the count). ``project_batch``
splits a batch across them (``jax.shard_map``), so each core runs its part of the loop as
one single-threaded program. Otherwise XLA splits every fused loop of every iteration over
the cores and joins them again, about 25 joins per iteration. The answers agree up to
rounding (``benchmarks/batch_split.py``). Computations that are not split still run on
device 0 with all cores, as before. Measured on the 2-core development machine (batch
1000 x 100, float32, planner mode, a quiet Intel AVX-512 host): 164.6-169.6 ms on one
device, 128-134 ms on two (benchmarks/README.md).
"""

from __future__ import annotations

import os

CPU_FLAGS = ("--xla_cpu_use_xnnpack=false", "--xla_cpu_experimental_ynn_fusion_type=",
             "--xla_cpu_prefer_vector_width=512")


def cpu_device_count(devices: int | None = None) -> int:
    """Host CPU devices to ask XLA for: ``devices`` if given, else ``DIFFPROJ_CPU_DEVICES`` if
    set, else the usable cores."""
    if devices is not None:
        if not isinstance(devices, int) or isinstance(devices, bool) or devices < 1:
            raise ValueError(f"devices must be a positive integer, got {devices!r}")
        return devices
    override = os.environ.get("DIFFPROJ_CPU_DEVICES", "").strip()
    if override:
        try:
            count = int(override)
        except ValueError:
            raise ValueError(f"DIFFPROJ_CPU_DEVICES must be a positive integer, got {override!r}") from None
        if count < 1:
            raise ValueError(f"DIFFPROJ_CPU_DEVICES must be a positive integer, got {override!r}")
        return count
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not on Linux
        return max(1, os.cpu_count() or 1)


def cpu_flags(devices: int | None = None) -> tuple[str, ...]:
    """``CPU_FLAGS`` plus the host device count (``cpu_device_count(devices)``)."""
    return (*CPU_FLAGS, f"--xla_force_host_platform_device_count={cpu_device_count(devices)}")


def configure_cpu(devices: int | None = None) -> bool:
    """Append ``cpu_flags(devices)`` to XLA_FLAGS if that can still take effect; True if applied.

    Nothing is changed at ``import diffproj``: the command-line tools, the benchmarks and the
    tests call this first thing; a library user who wants the split and the faster CPU
    settings calls ``diffproj.configure_cpu()`` before the first JAX computation (or sets
    XLA_FLAGS by hand). A flag already in XLA_FLAGS (by name) is left as the user set it;
    ``DIFFPROJ_KEEP_XLA_FLAGS=1`` turns the call into a no-op."""
    if os.environ.get("DIFFPROJ_KEEP_XLA_FLAGS"):
        return False
    try:
        import jaxlib
        from jax._src import xla_bridge
    except ImportError:  # pragma: no cover - jax is a dependency
        return False
    if not jaxlib.__version__.startswith("0.10.") or xla_bridge.backends_are_initialized():
        return False
    flags = cpu_flags(devices)
    current = os.environ.get("XLA_FLAGS", "")
    missing = [f for f in flags if f.split("=")[0] not in current]
    if missing:
        os.environ["XLA_FLAGS"] = " ".join([current, *missing]).strip()
    return True
