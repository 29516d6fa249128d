"""Saving and loading trained networks: ``NAME.eqx`` (equinox leaves) + ``NAME.json``
(kind, model config, SHA-256 of the .eqx, and how it was made)."""

from __future__ import annotations

import hashlib
import io
import json
from pathlib import Path
from typing import Any

import equinox as eqx
import jax

from ..io import atomic_write_bytes, atomic_write_json
from ..planners.learned import LearnedModel
from .models import CVAE, BehaviourMLP, ModelConfig
from .observation import to_observation

KINDS = {"cvae": CVAE, "mlp": BehaviourMLP}
WEIGHTS_DIR = Path(__file__).resolve().parent.parent / "data" / "weights"


class WeightsError(ValueError):
    """A weights file that is missing, corrupted, or of the wrong kind."""


def skeleton(kind: str, config: ModelConfig):
    if kind not in KINDS:
        raise WeightsError(f"unknown model kind {kind!r}; known kinds are {sorted(KINDS)}")
    return KINDS[kind](config, key=jax.random.PRNGKey(0))


def model_bytes(model) -> bytes:
    buf = io.BytesIO()
    eqx.tree_serialise_leaves(buf, model)
    return buf.getvalue()


def save_weights(path: str | Path, kind: str, model, metadata: dict[str, Any]) -> Path:
    """Write ``path`` (.eqx) and its .json description; returns the .eqx path."""
    path = Path(path).with_suffix(".eqx")
    data = model_bytes(model)
    atomic_write_bytes(path, data)
    atomic_write_json(path.with_suffix(".json"), {"kind": kind, "model": model.config.to_dict(),
                                                  "sha256": hashlib.sha256(data).hexdigest(),
                                                  "bytes": len(data)} | metadata)
    return path


def load_weights(path: str | Path, kind: str | None = None):
    """(model, description) from ``path`` (.eqx or .json); clear errors for every failure."""
    path = Path(path).with_suffix(".eqx")
    meta_path = path.with_suffix(".json")
    for p in (path, meta_path):
        if not p.exists():
            raise WeightsError(f"weights file {p} does not exist (train one with `diffproj train`, "
                               "or use the weights shipped in diffproj/data/weights)")
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError as exc:
        raise WeightsError(f"{meta_path} is not valid JSON: {exc}") from None
    if kind is not None and meta.get("kind") != kind:
        raise WeightsError(f"{path} holds a {meta.get('kind')!r} model, expected {kind!r}")
    data = path.read_bytes()
    if len(data) != meta.get("bytes") or hashlib.sha256(data).hexdigest() != meta.get("sha256"):
        raise WeightsError(f"{path} is corrupted or truncated ({len(data)} bytes, checksum does not match {meta_path})")
    try:
        config = ModelConfig.from_dict(meta["model"])
        model = eqx.tree_deserialise_leaves(io.BytesIO(data), skeleton(meta["kind"], config))
    except (KeyError, ValueError, RuntimeError, TypeError) as exc:
        raise WeightsError(f"{path} cannot be loaded: {exc}") from None
    return model, meta


def shipped_weights(name: str) -> Path:
    """Path of the CPU-preset weights shipped for planner ``name``."""
    kind = planner_kind(name)
    suffix = "-noproj" if name.endswith("-noproj") else ""
    return WEIGHTS_DIR / f"{kind}{suffix}-cpu.eqx"


def planner_kind(name: str) -> str:
    """The network kind a learned planner uses: 'cvae' (supervised*) or 'mlp' (self-supervised*)."""
    return "cvae" if name.startswith("supervised") else "mlp"


def load_planner_model(name: str, weights: str | Path | None = None) -> LearnedModel:
    """The network for learned planner ``name`` from ``weights`` (default: the shipped file),
    checked to be of the kind that planner uses; ``WeightsError`` on any failure."""
    path = Path(weights) if weights is not None else shipped_weights(name)
    network, meta = load_weights(path, planner_kind(name))
    return LearnedModel(network, meta, path, to_observation)
