"""The shared parts of every config: fields with a unit and a meaning, checks that name
their field, and strict construction from dicts (``diffproj.config`` re-exports them)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import field
from typing import Any, Mapping, TypeVar

T = TypeVar("T")


def unit_field(default: Any, unit: str, doc: str) -> Any:
    """A dataclass field with its unit and a one-line meaning (shown by ``describe``)."""
    return field(default=default, metadata={"unit": unit, "doc": doc})


def require(cond: bool, cls: type, name: str, msg: str) -> None:
    """Raise ValueError("Class.field: msg") unless ``cond``: config checks name their field."""
    if not cond:
        raise ValueError(f"{cls.__name__}.{name}: {msg}")


def require_finite(cls: type, name: str, value: Any) -> None:
    """Require ``value`` to be a finite int or float (not a bool)."""
    require(
        isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value),
        cls,
        name,
        f"must be a finite number, got {value!r}",
    )


class ConfigMixin:
    """Shared helpers: strict construction from dicts, and units for documentation."""

    @classmethod
    def from_dict(cls: type[T], values: Mapping[str, Any]) -> T:
        """Build from a flat mapping; unknown keys are an error that names them."""
        known = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(
                f"{cls.__name__}: unknown config key(s) {unknown}; known keys are {sorted(known)}"
            )
        return cls(**dict(values))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)  # type: ignore[call-overload]

    @classmethod
    def units(cls) -> dict[str, str]:
        return {f.name: f.metadata.get("unit", "-") for f in dataclasses.fields(cls)}  # type: ignore[arg-type]

    def replace(self: T, **changes: Any) -> T:
        cls = type(self)
        known = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
        unknown = sorted(set(changes) - known)
        if unknown:
            raise ValueError(f"{cls.__name__}: unknown config key(s) {unknown}")
        return dataclasses.replace(self, **changes)  # type: ignore[type-var]
