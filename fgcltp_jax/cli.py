"""Typed command lines over frozen config dataclasses, with named presets (tyro underneath)."""

from __future__ import annotations

import sys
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
