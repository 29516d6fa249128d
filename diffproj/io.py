"""Small I/O helpers: atomic writes, strict JSON, JSON Lines results, run-directory locks.

Results files never hold NaN or inf: ``strict_json`` turns them into ``null``. Files are
written through a temporary file in the same folder and a rename, so a crash or a full
disk leaves the previous version in place. ``JsonlWriter`` streams per-scene records as
they are produced (flushed and fsynced, so the cost per record is constant) into such a
temporary file and renames it at the end. ``RunLock`` keeps two runs out of one directory.
"""

from __future__ import annotations

import errno
import fcntl
import json
import math
import os
import socket
import stat
import sys
import tempfile
import time
from pathlib import Path
from typing import Any


def atomic_write_text(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` via a temporary file in the same folder and a rename."""
    atomic_write_bytes(path, text.encode())


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file in the same folder and a rename, so
    that ``path`` holds either its previous contents or all of ``data``. A failed write (a
    full disk) raises ``ResultsWriteError`` naming ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = None
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        _readable(Path(tmp))
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        _remove(tmp)
        raise ResultsWriteError(f"{path}: writing failed: {exc.strerror or exc}; its previous contents "
                                "are kept") from None
    except BaseException:
        _remove(tmp)
        raise


def _remove(tmp: str | None) -> None:
    if tmp is not None and os.path.exists(tmp):
        os.unlink(tmp)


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


class ResultsWriteError(OSError):
    """Writing results failed part-way (a full disk, an I/O error). The message is one line
    naming the file; files written by temporary file and rename keep their previous contents."""


def summary_path(path: str | Path) -> Path:
    """Where the final summary of a ``--json OUT`` run goes: OUT.summary.json."""
    path = Path(path)
    return path.with_name(path.name + ".summary.json")


def _is_special(path: Path) -> bool:
    """A device, pipe or socket (``/dev/null``, ``/dev/stdout``): written in place, never renamed over."""
    try:
        mode = path.stat().st_mode
    except OSError:
        return False
    return not (stat.S_ISREG(mode) or stat.S_ISDIR(mode))


class JsonlWriter:
    """JSON Lines results file: one strict-JSON record per line, flushed and fsynced per
    record (constant cost per record), then a summary.

    A run replaces OUT: the records stream into a temporary file next to it
    (``.OUT.<random>.partial``), which ``finish`` renames to OUT once the summary has been
    written atomically to OUT.summary.json. An interrupted or failed run therefore leaves
    the previous OUT and OUT.summary.json as they were (and its partial records in the
    temporary file, named on stderr). A device or pipe as OUT (``/dev/null``,
    ``/dev/stdout``) is written directly, and no summary file is written for it.

    Raises ``OutputPathError`` (one line naming the path) when the file, or the summary
    next to it, cannot be written; call it before any work so bad paths fail early. A write
    that fails later (a full disk) raises ``ResultsWriteError``, one line naming the file.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.summary = summary_path(self.path)
        self.special = _is_special(self.path)
        self._label = f"--json {str(path)!r}"
        for p in (self.path,) + (() if self.special else (self.summary,)):
            if p.is_dir():
                raise OutputPathError(f"{self._label}: {str(p)!r} is a directory, expected a file path")
        parent = self.path.parent if str(self.path.parent) else Path(".")
        if not parent.is_dir():
            raise OutputPathError(f"{self._label}: folder {str(parent)!r} does not exist")
        self._tmp: Path | None = None
        self._reported = False
        try:
            if self.special:
                self._fh = open(self.path, "w", encoding="utf-8")
            else:
                fd, tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".partial", dir=parent)
                self._tmp = Path(tmp)
                _readable(self._tmp)
                self._fh = os.fdopen(fd, "w", encoding="utf-8")
        except OSError as exc:
            raise OutputPathError(f"{self._label}: cannot write it ({exc.strerror})") from None
        if not self.special and not os.access(parent, os.W_OK):  # pragma: no cover - mkstemp fails first
            self._discard()
            raise OutputPathError(f"{self._label}: folder {str(parent)!r} is not writable")

    def _failed(self, exc: OSError, what: str) -> ResultsWriteError:
        self._reported = True  # the message names the temporary file; close() need not
        kept = "" if self.special else f"; the previous {self.path.name} and its summary are kept"
        partial = f", partial records in {str(self._tmp)!r}" if self._tmp is not None and self._tmp.exists() else ""
        return ResultsWriteError(f"{self._label}: {what} failed: {exc.strerror or exc}{kept}{partial}")

    def append(self, record: Any) -> None:
        try:
            self._fh.write(dumps_strict(record) + "\n")
            self._fh.flush()
            os.fsync(self._fh.fileno())
        except OSError as exc:
            if exc.errno == errno.EINVAL and self.special:  # fsync on a pipe or terminal: nothing to sync
                return
            raise self._failed(exc, "writing a record") from None

    def finish(self, summary: Any) -> None:
        """Close the records, write the summary atomically to OUT.summary.json, then move
        the records to OUT."""
        try:
            self._fh.close()
        except OSError as exc:
            raise self._failed(exc, "writing the records") from None
        if self.special:
            return
        try:
            atomic_write_json(self.summary, summary)
            os.replace(self._tmp, self.path)
        except OSError as exc:
            raise self._failed(exc, "writing the summary") from None
        self._tmp = None

    def close(self) -> None:
        """Close without finishing: the previous OUT stays; the records written so far stay
        in the temporary file (named on stderr), which is removed when it is empty."""
        if not self._fh.closed:
            try:
                self._fh.close()
            except OSError:
                pass
        if self._tmp is not None and self._tmp.exists():
            if self._tmp.stat().st_size == 0:
                self._tmp.unlink()
            elif not self._reported:
                print(f"note: {self._label}: the run did not finish; its records so far are in {str(self._tmp)!r} "
                      f"and {self.path.name} was left as it was", file=sys.stderr)
            self._tmp = None

    def _discard(self) -> None:
        self._fh.close()
        if self._tmp is not None and self._tmp.exists():
            self._tmp.unlink()
        self._tmp = None

    def __enter__(self) -> "JsonlWriter":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def _readable(path: Path) -> None:
    """mkstemp makes 0600; results should be readable like any file the umask allows."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(path, 0o666 & ~umask)


# ------------------------------------------------------------------------- run directories
def run_directory(path: str | Path, flag: str = "--out") -> Path:
    """``path`` as an existing, writable directory (created when missing); raises
    ``OutputPathError`` with one line naming it when it is a file or cannot be created."""
    path = Path(path)
    label = f"{flag} {str(path)!r}"
    if path.exists() and not path.is_dir():
        raise OutputPathError(f"{label} is a file, expected a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputPathError(f"{label}: cannot create the directory ({exc.strerror})") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise OutputPathError(f"{label}: the directory is not writable")
    return path


class RunLockedError(RuntimeError):
    """Another process holds a run directory's lock; the message names it (one line)."""


class RunLock:
    """An exclusive lock on a run directory (``bench --out``, ``collect --out``, ``train
    --out``): ``fcntl.flock`` on ``DIR/<name>``, which holds the holder's pid, host, command
    and start time while it runs. A second run asks without waiting and raises
    ``RunLockedError`` naming the holder. The kernel drops the lock when the holder exits,
    however it exits, so a stale lock file never blocks a later run.
    """

    def __init__(self, directory: str | Path, name: str = ".lock", *, what: str = "run directory"):
        self.directory = Path(directory)
        self.path = self.directory / name
        self.what = what
        self._fh = None

    def acquire(self) -> "RunLock":
        self._fh = open(self.path, "a+", encoding="utf-8")
        try:
            fcntl.flock(self._fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                self._fh.close()
                raise
            self._fh.seek(0)
            holder = _holder_text(self._fh.read())
            self._fh.close()
            self._fh = None
            raise RunLockedError(f"{self.directory} is in use by another run ({holder}; lock {self.path}): "
                                 "wait for it to finish or use another --out") from None
        info = {"pid": os.getpid(), "host": socket.gethostname(), "command": " ".join(sys.argv),
                "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        self._fh.seek(0)
        self._fh.truncate()
        self._fh.write(json.dumps(info) + "\n")
        self._fh.flush()
        return self

    def release(self) -> None:
        if self._fh is not None:
            try:
                self._fh.seek(0)
                self._fh.truncate()
            finally:
                fcntl.flock(self._fh, fcntl.LOCK_UN)
                self._fh.close()
                self._fh = None

    def __enter__(self) -> "RunLock":
        return self.acquire()

    def __exit__(self, *exc: Any) -> None:
        self.release()


def _holder_text(text: str) -> str:
    try:
        info = json.loads(text)
        return (f"pid {info['pid']} on {info['host']}, started {info['started']}: {info['command']}")
    except (ValueError, KeyError, TypeError):
        return "holder unknown"
