"""Typed config dataclasses <-> plain dicts (for checkpoints and JSON), nested ones included."""

from __future__ import annotations

import dataclasses
import typing
from typing import TYPE_CHECKING, Any, TypeVar

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

T = TypeVar("T", bound="DataclassInstance")


def to_dict(cfg: Any) -> dict:
    """A nested config dataclass as a JSON-friendly dict."""
    return dataclasses.asdict(cfg)


def from_dict(cls: type[T], data: dict) -> T:
    """Rebuild ``cls`` from :func:`to_dict` output; unknown keys are an error, missing keys
    take their defaults (so older checkpoints keep loading when a field is added)."""
    if not isinstance(data, dict):
        raise TypeError(f"{cls.__name__} config must be a dict, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise TypeError(f"unknown {cls.__name__} fields {sorted(unknown)}")
    kwargs = {}
    for name, value in data.items():
        typ = hints[name]
        if dataclasses.is_dataclass(typ) and isinstance(typ, type) and isinstance(value, dict):
            value = from_dict(typ, value)
        elif isinstance(value, list) and typing.get_origin(typ) is tuple:
            value = tuple(value)
        kwargs[name] = value
    return cls(**kwargs)
