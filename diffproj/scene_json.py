"""The JSON exchange format of scenes (``docs/scene-format.md``): reading, writing, and
the built-in scenes.

``SceneSpec`` is a named ``Scene`` with its optional behavioural inputs. Every reader
validates and raises ``SceneError`` naming the file, the scene and the field; the reader
also enforces the physical ranges below, so that absurd numbers are refused before any
solving.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping, NamedTuple

import numpy as np

from .scene import Scene, SceneError, make_scene

#: where the format and the reader's rules are documented (named in error messages)
FORMAT_DOC = "docs/scene-format.md"

# Physical ranges the file reader enforces (docs/scene-format.md). Positions are relative
# to the ego, speeds and accelerations in the road frame.
POSITION_LIMIT = 1e4  # m: |lanes.lower|, |lanes.upper|, |obstacle x|, |obstacle y|, |offset|
SPEED_LIMIT = 100.0  # m/s: 0 <= ego.vx, behaviour speeds, v_des <= this; |vy|, |obstacle v| <= this
ACCELERATION_LIMIT = 50.0  # m/s^2: |ego.ax|, |ego.ay|
MAX_BEHAVIOURS = 100_000  # behavioural inputs per scene
MAX_NAME_LENGTH = 200  # characters
MAX_FILE_BYTES = 256 * 1024 * 1024  # a scene file larger than this is refused


@dataclass(frozen=True)
class SceneSpec:
    """A named scene from a file, with its optional behavioural inputs (B, 8) [v1..v4, y1..y4]."""

    name: str
    scene: Scene
    behaviour: np.ndarray | None = None
    v_des_given: bool = False

    def to_json(self) -> dict[str, Any]:
        return scene_to_json(self)


_TOP_FIELDS = {"name", "lanes", "ego", "obstacles", "v_des", "behaviour"}
_REQUIRED = {"name", "lanes", "ego"}
_LANE_FIELDS = {"lower", "upper"}
_EGO_FIELDS = {"vx", "vy", "ax", "ay"}
_OBS_FIELDS = {"x", "y", "vx", "vy"}
_BEH_FIELDS = {"speeds", "offsets"}


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:20] + "..." + text[-8:] + f" ({len(text)} characters)"


def _number(value: Any, where: str, lo: float | None = None, hi: float | None = None, unit: str = "") -> float:
    """A finite JSON number, within [lo, hi] when given (the message names the range)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise SceneError(f"{where} must be a number, got {_short(value)}")
    try:
        out = float(value)
    except OverflowError:  # an integer literal beyond float range (e.g. 400 digits)
        raise SceneError(f"{where} must be a finite number, got an integer of {len(str(abs(value)))} digits") from None
    if not math.isfinite(out):
        raise SceneError(f"{where} must be finite, got {_short(value)}")
    if (lo is not None and out < lo) or (hi is not None and out > hi):
        raise SceneError(f"{where} must lie in [{lo:g}, {hi:g}]{' ' + unit if unit else ''}, got {out:g}")
    return out


def _check_keys(obj: Any, allowed: set[str], required: set[str], where: str) -> None:
    if not isinstance(obj, Mapping):
        raise SceneError(f"{where} must be an object, got {type(obj).__name__}")
    unknown = sorted(set(obj) - allowed)
    if unknown:
        raise SceneError(f"{where}: unknown field(s) {unknown}")
    missing = sorted(required - set(obj))
    if missing:
        raise SceneError(f"{where}: missing required field(s) {missing}")


def scene_from_json(obj: Mapping[str, Any], *, max_obstacles: int = 10, num_segments: int = 4,
                    default_v_des: float = 20.0, index: int = 0) -> SceneSpec:
    """Parse one scene object of the exchange format (strict: unknown fields are errors)."""
    label = obj.get("name") if isinstance(obj, Mapping) and isinstance(obj.get("name"), str) else f"#{index}"
    where = f"scene {label!r}"
    _check_keys(obj, _TOP_FIELDS, _REQUIRED, where)
    name = obj["name"]
    if not isinstance(name, str) or not name or len(name) > MAX_NAME_LENGTH:
        raise SceneError(f"{where}: field 'name' must be a non-empty string of at most {MAX_NAME_LENGTH} characters")
    pos = (-POSITION_LIMIT, POSITION_LIMIT, "m")
    lanes = obj["lanes"]
    _check_keys(lanes, _LANE_FIELDS, _LANE_FIELDS, f"{where}: field 'lanes'")
    lower = _number(lanes["lower"], f"{where}: field 'lanes.lower'", *pos)
    upper = _number(lanes["upper"], f"{where}: field 'lanes.upper'", *pos)
    if not lower < upper:
        raise SceneError(f"{where}: field 'lanes' needs lower < upper, got lower={lower}, upper={upper}")
    ego = obj["ego"]
    _check_keys(ego, _EGO_FIELDS, {"vx", "vy"}, f"{where}: field 'ego'")
    ranges = {"vx": (0.0, SPEED_LIMIT, "m/s"), "vy": (-SPEED_LIMIT, SPEED_LIMIT, "m/s"),
              "ax": (-ACCELERATION_LIMIT, ACCELERATION_LIMIT, "m/s^2"),
              "ay": (-ACCELERATION_LIMIT, ACCELERATION_LIMIT, "m/s^2")}
    ego_vec = [_number(ego.get(k, 0.0), f"{where}: field 'ego.{k}'", *ranges[k]) for k in ("vx", "vy", "ax", "ay")]
    obstacles = obj.get("obstacles", [])
    if not isinstance(obstacles, list):
        raise SceneError(f"{where}: field 'obstacles' must be a list")
    if len(obstacles) > max_obstacles:
        raise SceneError(f"{where}: field 'obstacles' has {len(obstacles)} entries, more than "
                         f"the planner's {max_obstacles} slots")
    rows = []
    for i, o in enumerate(obstacles):
        _check_keys(o, _OBS_FIELDS, _OBS_FIELDS, f"{where}: field 'obstacles[{i}]'")
        orange = {"x": pos, "y": pos, "vx": (-SPEED_LIMIT, SPEED_LIMIT, "m/s"), "vy": (-SPEED_LIMIT, SPEED_LIMIT, "m/s")}
        rows.append([_number(o[k], f"{where}: field 'obstacles[{i}].{k}'", *orange[k]) for k in ("x", "y", "vx", "vy")])
    v_des_given = "v_des" in obj
    v_des = (_number(obj["v_des"], f"{where}: field 'v_des'", 0.0, SPEED_LIMIT, "m/s") if v_des_given
             else default_v_des)
    if v_des < 0:
        raise SceneError(f"{where}: field 'v_des' must be >= 0, got {v_des}")
    behaviour = None
    if "behaviour" in obj:
        items = obj["behaviour"]
        if not isinstance(items, list) or not items:
            raise SceneError(f"{where}: field 'behaviour' must be a non-empty list")
        if len(items) > MAX_BEHAVIOURS:
            raise SceneError(f"{where}: field 'behaviour' has {len(items)} entries, at most {MAX_BEHAVIOURS} allowed")
        beh = []
        for i, item in enumerate(items):
            loc = f"{where}: field 'behaviour[{i}]'"
            _check_keys(item, _BEH_FIELDS, _BEH_FIELDS, loc)
            for key in ("speeds", "offsets"):
                if not isinstance(item[key], list) or len(item[key]) != num_segments:
                    raise SceneError(f"{loc}.{key} must be a list of {num_segments} numbers")
            speeds = [_number(v, f"{loc}.speeds[{k}]", 0.0, SPEED_LIMIT, "m/s") for k, v in enumerate(item["speeds"])]
            offsets = [_number(v, f"{loc}.offsets[{k}]", *pos) for k, v in enumerate(item["offsets"])]
            beh.append(speeds + offsets)
        behaviour = np.asarray(beh, dtype=np.float64)
    scene = make_scene(lanes=(lower, upper), ego=ego_vec, obstacles=rows, v_des=v_des,
                       max_obstacles=max_obstacles, name=name)
    return SceneSpec(name=name, scene=scene, behaviour=behaviour, v_des_given=v_des_given)


class SceneFileResult(NamedTuple):
    """Scenes that parsed, and (name-or-index, message) for those that did not."""

    specs: list[SceneSpec]
    errors: list[tuple[str, str]]


def parse_scene_document(doc: Any, *, strict: bool = True, source: str | Path | None = None,
                         **kwargs: Any) -> SceneFileResult:
    """Parse a ``{"scenes": [...]}`` document (``source``: the file it came from, named in
    file-level errors).

    strict=True raises on the first bad scene; strict=False collects per-scene errors so
    that one bad scene does not stop the others.
    """
    where = f"scene file {str(source)!r}" if source is not None else "scene file"
    if not isinstance(doc, Mapping):
        raise SceneError(f"{where} must contain a JSON object with a 'scenes' list, got a "
                         f"{_json_type(doc)} at the top level")
    unknown = sorted(set(doc) - {"scenes"})
    if unknown:
        raise SceneError(f"{where}: unknown top-level field(s) {unknown}")
    if "scenes" not in doc:
        raise SceneError(f"{where}: missing the top-level field 'scenes' (a list of scenes)")
    if not isinstance(doc.get("scenes"), list):
        raise SceneError(f"{where}: field 'scenes' must be a list, got a {_json_type(doc['scenes'])}")
    specs: list[SceneSpec] = []
    errors: list[tuple[str, str]] = []
    seen: set[str] = set()
    for i, obj in enumerate(doc["scenes"]):
        label = obj.get("name") if isinstance(obj, Mapping) and isinstance(obj.get("name"), str) else f"#{i}"
        try:
            spec = scene_from_json(obj, index=i, **kwargs)
            if spec.name in seen:
                raise SceneError(f"scene {spec.name!r}: field 'name' is a duplicate within the file")
            seen.add(spec.name)
            specs.append(spec)
        except SceneError as exc:
            if strict:
                raise
            errors.append((label, str(exc)))
    return SceneFileResult(specs, errors)


def _json_type(value: Any) -> str:
    """The JSON name of a parsed value's type (for messages)."""
    if isinstance(value, bool):
        return "boolean"
    if value is None:
        return "null"
    for kind, name in ((Mapping, "object"), (list, "list"), (str, "string"), ((int, float), "number")):
        if isinstance(value, kind):
            return name
    return type(value).__name__


class _DuplicateKey(ValueError):
    pass


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    """json object hook: an object that names a key twice is an error (JSON parsers differ
    on which value wins, so the file is ambiguous)."""
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise _DuplicateKey(key)
        out[key] = value
    return out


def read_scene_document(path: str | Path) -> Any:
    """The parsed JSON of a scene file. Every way a file can be unreadable (missing, a
    folder, unreadable, too large, binary, not UTF-8, not JSON, a key given twice in one
    object, numbers beyond the JSON parser's limits, nesting too deep) raises
    ``SceneError`` naming the file."""
    path = Path(path)
    where = f"scene file {str(path)!r}"
    try:
        if path.is_dir():
            raise SceneError(f"{where} is a directory, expected a JSON file")
        size = path.stat().st_size
        if size > MAX_FILE_BYTES:
            raise SceneError(f"{where} has {size} bytes, more than the {MAX_FILE_BYTES} allowed")
        data = path.read_bytes()
    except FileNotFoundError:
        raise SceneError(f"{where} does not exist") from None
    except OSError as exc:
        raise SceneError(f"{where} cannot be read: {exc.strerror or exc}") from None
    if data.startswith((b"\xff\xfe", b"\xfe\xff")) or (len(data) > 1 and (data[0] == 0) != (data[1] == 0)):
        raise SceneError(f"{where} looks like UTF-16 text; save it as UTF-8")
    if b"\x00" in data:
        raise SceneError(f"{where} is a binary file (it contains NUL bytes), expected UTF-8 JSON text")
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise SceneError(f"{where} is not UTF-8 text (byte {exc.start} is 0x{data[exc.start]:02x}); "
                         "save it as UTF-8") from None
    try:
        return json.loads(text, object_pairs_hook=_no_duplicates)
    except _DuplicateKey as exc:
        raise SceneError(f"{where} gives the key {str(exc)!r} twice in one object; each key may appear "
                         "once") from None
    except json.JSONDecodeError as exc:
        raise SceneError(f"{where} is not valid JSON: {exc}") from None
    except RecursionError:
        raise SceneError(f"{where} is nested too deeply to be a scene file") from None
    except ValueError as exc:  # e.g. an integer literal beyond Python's digit limit
        raise SceneError(f"{where} is not usable JSON: {exc}") from None


def load_scenes(path: str | Path, *, strict: bool = True, **kwargs: Any) -> SceneFileResult:
    """Read a scene file (see ``read_scene_document``); errors raise ``SceneError``."""
    doc = read_scene_document(path)
    try:
        return parse_scene_document(doc, strict=strict, source=path, **kwargs)
    except RecursionError:  # deep nesting inside a field: repr/validation of a huge tree
        raise SceneError(f"scene file {str(path)!r} is nested too deeply to be a scene file") from None


def scene_to_json(spec: SceneSpec) -> dict[str, Any]:
    """The exchange-format object for a scene (inverse of ``scene_from_json``)."""
    s = spec.scene
    ego = np.asarray(s.ego, dtype=np.float64)
    lanes = np.asarray(s.lanes, dtype=np.float64)
    obs = np.asarray(s.obstacles, dtype=np.float64)
    mask = np.asarray(s.mask) > 0
    out: dict[str, Any] = {
        "name": spec.name,
        "lanes": {"lower": float(lanes[0]), "upper": float(lanes[1])},
        "ego": {"vx": float(ego[0]), "vy": float(ego[1]), "ax": float(ego[2]), "ay": float(ego[3])},
        "obstacles": [{"x": float(o[0]), "y": float(o[1]), "vx": float(o[2]), "vy": float(o[3])}
                      for o in obs[mask]],
        "v_des": float(np.asarray(s.v_des)),
    }
    if spec.behaviour is not None:
        half = spec.behaviour.shape[1] // 2
        out["behaviour"] = [{"speeds": [float(v) for v in row[:half]],
                             "offsets": [float(v) for v in row[half:]]} for row in spec.behaviour]
    return out


def dump_scenes(specs: Iterable[SceneSpec]) -> dict[str, Any]:
    return {"scenes": [scene_to_json(s) for s in specs]}


def builtin_scene_path() -> Path:
    return Path(__file__).parent / "data" / "scenes.json"


def builtin_scenes(**kwargs: Any) -> list[SceneSpec]:
    """The scenes ``diffproj plan`` uses when no file is given."""
    return load_scenes(builtin_scene_path(), **kwargs).specs


def iter_names(specs: Iterable[SceneSpec]) -> Iterator[str]:
    return (s.name for s in specs)
