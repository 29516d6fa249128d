"""XLA CPU settings that make the projection faster, applied before JAX starts its backend.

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
"""

from __future__ import annotations

import os

CPU_FLAGS = ("--xla_cpu_use_xnnpack=false", "--xla_cpu_experimental_ynn_fusion_type=",
             "--xla_cpu_prefer_vector_width=512")


def apply_cpu_flags() -> bool:
    """Append ``CPU_FLAGS`` to XLA_FLAGS if that can still take effect; True if applied."""
    if os.environ.get("DIFFPROJ_KEEP_XLA_FLAGS"):
        return False
    try:
        import jaxlib
        from jax._src import xla_bridge
    except ImportError:  # pragma: no cover - jax is a dependency
        return False
    if not jaxlib.__version__.startswith("0.10.") or xla_bridge.backends_are_initialized():
        return False
    current = os.environ.get("XLA_FLAGS", "")
    missing = [f for f in CPU_FLAGS if f.split("=")[0] not in current]
    if missing:
        os.environ["XLA_FLAGS"] = " ".join([current, *missing]).strip()
    return True
