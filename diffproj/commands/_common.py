"""What every subcommand shares: the dtype switch and the exit-3 handler."""

from __future__ import annotations

import sys


def set_dtype(name: str) -> None:
    """float64 enables JAX's x64 mode; float32 leaves it off."""
    import jax

    jax.config.update("jax_enable_x64", name == "float64")


def unexpected(exc: Exception) -> int:
    """Exit 3: a results file that could not be written is one line; anything else is a bug
    and gets its traceback."""
    from ..io import ResultsWriteError
    from ..jobs import TaskLostError

    if isinstance(exc, (ResultsWriteError, TaskLostError)):
        print(f"error: {exc} (exit 3)", file=sys.stderr)
        return 3
    import traceback

    traceback.print_exception(exc)
    print("internal error (exit 3): please report it with the traceback above", file=sys.stderr)
    return 3
