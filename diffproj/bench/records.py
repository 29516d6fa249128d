"""Append-only JSONL episode records.

Each finished episode is appended as one line with a single ``write`` on an O_APPEND file
and fsynced, so an interrupted run loses at most the episode in flight. A torn last line
(a crash during that write) is detected when the file is opened again and cut off.
"""

from __future__ import annotations

import errno
import json
import os
import sys
from pathlib import Path
from typing import Any, Iterable

from ..io import ResultsWriteError


class RecordFileError(ValueError):
    """A records file that cannot be read (a bad line before the last one)."""


def read_records(path: str | Path, *, repair: bool = False) -> list[dict[str, Any]]:
    """All records in ``path`` ([] if it does not exist).

    A last line that is not complete JSON is reported on stderr and skipped; with ``repair``
    the file is truncated to drop it, so that appends continue from a clean line.
    """
    path = Path(path)
    if not path.exists():
        return []
    data = path.read_bytes()
    records: list[dict[str, Any]] = []
    offset = 0
    lines = data.split(b"\n")
    for i, line in enumerate(lines):
        last = i == len(lines) - 1
        if not line.strip():
            offset += len(line) + 1
            continue
        try:
            obj = json.loads(line)
            if not isinstance(obj, dict) or (last and not data.endswith(b"\n")):
                raise ValueError("incomplete")
        except ValueError:
            if i >= len(lines) - 2 and (last or all(not x.strip() for x in lines[i + 1:])):
                print(f"warning: {path}: dropping a torn last record (line {i + 1}, "
                      f"{len(line)} bytes; the run was interrupted while writing it)", file=sys.stderr)
                if repair:
                    with open(path, "r+b") as fh:
                        fh.truncate(offset)
                break
            raise RecordFileError(f"{path}: line {i + 1} is not a JSON object") from None
        records.append(obj)
        offset += len(line) + 1
    return records


def append_record(path: str | Path, record: dict[str, Any]) -> None:
    """Append one record as a line (one write call, then fsync). A failed write (a full
    disk) raises ``ResultsWriteError`` naming the file; a partial line it leaves is the torn
    last line that the next run cuts off."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    line = (json.dumps(record, allow_nan=False, sort_keys=True) + "\n").encode()
    try:
        fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            written = os.write(fd, line)
            if written != len(line):
                raise OSError(errno.ENOSPC, f"short write ({written} of {len(line)} bytes)")
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError as exc:
        raise ResultsWriteError(f"{path}: appending a record failed: {exc.strerror or exc}; the records "
                                "before it are kept") from None


def without_timing(records: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    """Records minus their wall-clock parts (what must be identical for the same seed)."""
    return [{k: v for k, v in r.items() if k != "timing"} for r in records]
