"""What every subcommand shares: the dtype switch, the exit-3 handler and the wrapper that
gives a subcommand the documented exit codes."""

from __future__ import annotations

import argparse
import sys
from typing import Callable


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


def guarded(command: Callable[[argparse.Namespace], int], refused: tuple[type[Exception], ...] | None = None):
    """``command`` with the documented exit codes: what it returns (0, 1, 2); 2 with one line
    for an exception of ``refused`` (default: a run directory held by another run,
    ``io.RunLockedError``); 3 for a results write that failed or a bug (``unexpected``)."""
    def run(args: argparse.Namespace) -> int:
        if refused is None:
            from ..io import RunLockedError

            one_line: tuple[type[Exception], ...] = (RunLockedError,)
        else:
            one_line = refused
        try:
            return command(args)
        except one_line as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        except KeyboardInterrupt:
            raise
        except Exception as exc:
            return unexpected(exc)

    run.__name__ = run.__qualname__ = command.__name__
    run.__doc__ = command.__doc__
    return run
