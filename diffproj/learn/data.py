"""Expert data on disk: one compressed .npz shard per episode and a manifest.

``manifest.json`` lists every shard with its row count, byte size and SHA-256, plus the
recipe (preset, seeds, CEM settings) that produced it. A shard is written to a temporary
file and renamed, then the manifest is rewritten atomically, so an interrupted collection
keeps every finished episode and resumes after it. Each shard is checked against the
manifest when a collection resumes (``shard_problems``: a missing, truncated or foreign
shard is named and collected again) and when loading (a bad shard is named, never loaded).
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import io
import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from ..config import PlannerConfig
from ..io import atomic_write_bytes, atomic_write_json
from .observation import observation_size


def dataset_fields(config: PlannerConfig = PlannerConfig()) -> dict[str, tuple[tuple[int, ...], Any]]:
    """name: (per-row shape, dtype) of the rows collected with planner configuration
    ``config``: K = projection.problem.max_obstacles slots, m segments, n coefficients, num samples."""
    k = config.projection.problem.max_obstacles
    return {
        "observation": ((observation_size(k),), np.float32),
        "mask": ((k,), np.float32),
        "expert": ((2 * config.basis.num_samples,), np.float32),  # num x then num y, m, ego-relative
        "behaviour": ((config.behaviour.num_inputs,), np.float32),
        "multipliers": ((2 * config.basis.num_coefficients,), np.float32),
        "ego": ((4,), np.float32),
        "lanes": ((2,), np.float32),
        "obstacles": ((k, 4), np.float32),
        "v_des": ((), np.float32),
        "residual": ((), np.float32),
        "seed": ((), np.int64),
        "step": ((), np.int64),
    }


FIELDS = dataset_fields()  # the default PlannerConfig's: observation (55,), expert (200,), ...


class DatasetError(ValueError):
    """A dataset directory that cannot be used; the message names the file and the problem."""


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def manifest_path(directory: str | Path) -> Path:
    return Path(directory) / "manifest.json"


def read_manifest(directory: str | Path) -> dict[str, Any]:
    path = manifest_path(directory)
    if not path.exists():
        return {"format": 1, "shards": [], "recipe": None}
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{path} is not valid JSON: {exc}") from None
    if manifest.get("format") != 1 or not isinstance(manifest.get("shards"), list):
        raise DatasetError(f"{path} is not a diffproj dataset manifest")
    return manifest


@contextlib.contextmanager
def _manifest_lock(directory: Path):
    """Hold an exclusive lock on the dataset directory, so that collections running side by side
    (one process per road, say) never lose each other's manifest entries."""
    with open(directory / ".manifest.lock", "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def write_shard(directory: str | Path, name: str, rows: dict[str, np.ndarray], *, episode_seed: int,
                recipe: dict[str, Any], extra: dict[str, Any] | None = None,
                fields: dict[str, tuple[tuple[int, ...], Any]] = FIELDS) -> dict[str, Any]:
    """Write one shard and register it in the manifest; returns its manifest entry. Every
    row must have the shapes of ``fields`` (``dataset_fields`` of the planner configuration
    the rows were collected with)."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    with _manifest_lock(directory):
        return _write_shard_locked(directory, name, rows, episode_seed=episode_seed, recipe=recipe, extra=extra,
                                   fields=fields)


def _write_shard_locked(directory: Path, name: str, rows: dict[str, np.ndarray], *, episode_seed: int,
                        recipe: dict[str, Any], extra: dict[str, Any] | None,
                        fields: dict[str, tuple[tuple[int, ...], Any]]) -> dict[str, Any]:
    manifest = read_manifest(directory)
    if manifest["recipe"] is not None and manifest["recipe"] != recipe:
        raise DatasetError(f"{directory} holds data collected with another recipe: {manifest['recipe']}")
    n = None
    arrays = {}
    for key, (shape, dtype) in fields.items():
        if key not in rows:
            raise DatasetError(f"shard {name}: missing field {key!r}")
        arr = np.asarray(rows[key], dtype=dtype)
        if arr.shape[1:] != shape or (n is not None and arr.shape[0] != n):
            raise DatasetError(f"shard {name}: field {key!r} has shape {arr.shape}, expected (n,) + {shape}")
        n = arr.shape[0]
        arrays[key] = arr
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    data = buf.getvalue()
    atomic_write_bytes(directory / name, data)
    entry = {"file": name, "rows": int(n or 0), "bytes": len(data), "sha256": _sha256(data),
             "episode_seed": int(episode_seed)} | (extra or {})
    manifest["recipe"] = recipe
    manifest["shards"] = [s for s in manifest["shards"] if s["file"] != name] + [entry]
    atomic_write_json(manifest_path(directory), manifest)
    return entry


def load_dataset(directory: str | Path) -> dict[str, np.ndarray]:
    """All rows of a dataset, concatenated; every shard verified against the manifest."""
    directory = Path(directory)
    manifest = read_manifest(directory)
    if not manifest["shards"]:
        raise DatasetError(f"{directory} has no shards (run `diffproj collect --out {directory}` first)")
    parts: dict[str, list[np.ndarray]] = {k: [] for k in FIELDS}
    for entry in manifest["shards"]:
        path = directory / entry["file"]
        if not path.exists():
            raise DatasetError(f"shard {path} is listed in the manifest but missing")
        data = path.read_bytes()
        problem = _shard_problem(data, entry)
        if problem:
            raise DatasetError(f"shard {path} is truncated or corrupted ({problem}): re-run the `diffproj "
                               "collect` that made it, which collects it again")
        try:
            with np.load(io.BytesIO(data)) as npz:
                for key in FIELDS:
                    parts[key].append(npz[key])
        except (zipfile.BadZipFile, KeyError, ValueError) as exc:
            raise DatasetError(f"shard {path} cannot be read: {exc}") from None
    return {k: np.concatenate(v) for k, v in parts.items()}


def _shard_problem(data: bytes, entry: dict[str, Any]) -> str | None:
    """Why ``data`` is not the shard ``entry`` of the manifest describes, or None."""
    if len(data) != entry.get("bytes"):
        return f"{len(data)} bytes, the manifest says {entry.get('bytes')}"
    if _sha256(data) != entry.get("sha256"):
        return "its SHA-256 differs from the manifest's: a foreign or altered file"
    return None


def shard_problems(directory: str | Path) -> dict[str, str]:
    """file name -> what is wrong with it, for every manifest entry whose shard is missing,
    truncated or not the file the manifest lists (size and SHA-256)."""
    directory = Path(directory)
    problems = {}
    for entry in read_manifest(directory)["shards"]:
        path = directory / entry["file"]
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            problems[entry["file"]] = "missing"
            continue
        except OSError as exc:
            problems[entry["file"]] = f"cannot be read ({exc.strerror})"
            continue
        problem = _shard_problem(data, entry)
        if problem:
            problems[entry["file"]] = problem
    return problems


def finished_shards(directory: str | Path) -> set[str]:
    """The shards of the manifest whose files match it (size and SHA-256)."""
    bad = shard_problems(directory)
    return {s["file"] for s in read_manifest(directory)["shards"] if s["file"] not in bad}
