"""Small I/O helpers: atomic writes, strict JSON, and append-only JSON Lines.

Results files never hold NaN or inf: ``strict_json`` turns them into ``null``. Per-scene
records are appended to a JSON Lines file as they are produced (flushed and fsynced, so
the cost per record is constant and an interrupted run keeps what it had); summaries are
written atomically at the end.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any


def atomic_write_text(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` via a temporary file in the same folder and a rename."""
    atomic_write_bytes(path, text.encode())


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file in the same folder and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; results should be readable like any file
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def strict_json(obj: Any) -> Any:
    """A copy of ``obj`` that ``json.dumps(allow_nan=False)`` accepts: NaN/inf -> None,
    NumPy scalars and arrays -> Python numbers and lists, tuples -> lists."""
    if isinstance(obj, dict):
        return {str(k): strict_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strict_json(v) for v in obj]
    if isinstance(obj, bool) or obj is None or isinstance(obj, str):
        return obj
    if hasattr(obj, "tolist") and not isinstance(obj, (int, float)):  # NumPy / JAX arrays and scalars
        return strict_json(obj.tolist())
    if isinstance(obj, int):
        return int(obj)
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    return obj


def dumps_strict(obj: Any, **kwargs: Any) -> str:
    return json.dumps(strict_json(obj), allow_nan=False, **kwargs)


def atomic_write_json(path: str | Path, obj: Any) -> None:
    """Strict JSON (NaN/inf written as null), atomically."""
    atomic_write_text(path, dumps_strict(obj, indent=1) + "\n")


class OutputPathError(ValueError):
    """An output path that cannot be written (a directory, a missing or read-only folder)."""


def summary_path(path: str | Path) -> Path:
    """Where the final summary of a ``--json OUT`` run goes: OUT.summary.json."""
    path = Path(path)
    return path.with_name(path.name + ".summary.json")


class JsonlWriter:
    """Append-only JSON Lines file: one strict-JSON record per line, flushed and fsynced
    per record (constant cost per record). Opening truncates: a run starts a new file.

    Raises ``OutputPathError`` (one line naming the path) when the file, or the summary
    next to it, cannot be written; call it before any work so bad paths fail early.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.summary = summary_path(self.path)
        for p in (self.path, self.summary):
            if p.is_dir():
                raise OutputPathError(f"--json {str(path)!r}: {str(p)!r} is a directory, expected a file path")
        parent = self.path.parent if str(self.path.parent) else Path(".")
        if not parent.is_dir():
            raise OutputPathError(f"--json {str(path)!r}: folder {str(parent)!r} does not exist")
        try:
            self._fh = open(self.path, "w", encoding="utf-8")
        except OSError as exc:
            raise OutputPathError(f"--json {str(path)!r}: cannot write it ({exc.strerror})") from None
        if not os.access(parent, os.W_OK):
            self._fh.close()
            raise OutputPathError(f"--json {str(path)!r}: folder {str(parent)!r} is not writable")

    def append(self, record: Any) -> None:
        self._fh.write(dumps_strict(record) + "\n")
        self._fh.flush()
        os.fsync(self._fh.fileno())

    def finish(self, summary: Any) -> None:
        """Close the records and write the summary atomically to OUT.summary.json."""
        self.close()
        atomic_write_json(self.summary, summary)

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.close()

    def __enter__(self) -> "JsonlWriter":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
