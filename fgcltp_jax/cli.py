"""Typed command lines over frozen config dataclasses, with named presets (tyro underneath)."""

from __future__ import annotations

import dataclasses
import sys
import typing
from typing import TypeVar

import tyro

T = TypeVar("T")


def parse_with_presets(cls: type[T], presets: dict[str, T], default: str, argv: list[str] | None = None, description: str | None = None) -> T:
    """``[PRESET] [--field value ...]``: start from a named preset (``default`` when none is given), then
    override any field from the command line."""
    argv = list(sys.argv[1:] if argv is None else argv)
    preset = default
    if argv and not argv[0].startswith("-"):
        preset = argv.pop(0)
        if preset not in presets:
            raise SystemExit(f"unknown preset {preset!r}; choose from {sorted(presets)}")
    return tyro.cli(cls, default=presets[preset], args=argv, description=description)


def from_dict(cls: type[T], values: dict) -> T:
    """A frozen config dataclass from its ``dataclasses.asdict`` form read back from JSON: nested
    dataclasses rebuilt, lists made tuples, unknown keys refused (a record of another config)."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise ValueError(f"{cls.__name__} has no field(s) {unknown}; the record is of another config or version")
    kwargs = {}
    for name, value in values.items():
        kind = _dataclass_in(hints[name])
        kwargs[name] = from_dict(kind, value) if kind is not None and isinstance(value, dict) else _tuples(value)
    return cls(**kwargs)


def _dataclass_in(hint) -> type | None:
    """The dataclass a field's type names (``X`` or ``X | None``), if any."""
    if dataclasses.is_dataclass(hint):
        return hint
    for arg in typing.get_args(hint):
        if dataclasses.is_dataclass(arg):
            return arg
    return None


def _tuples(value):
    return tuple(_tuples(v) for v in value) if isinstance(value, list) else value
