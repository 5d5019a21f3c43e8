"""Evaluation, tables and plots; the registry of evaluators (as big_vision's ``evaluators``).

An evaluator is looked up by name, says what it needs, runs on it and lays its results out as tables:

    probes = get("probes")
    probes.needs                 # Needs(features=(("gelstereo2", "train"), ("gelstereo2", "test")), model=False)
    result = probes.run(inputs)  # a JSON-able dict
    results = probes.run_many([inputs_s0, inputs_s1])  # several rows' (seeds'), fitted together where it can
    probes.tables({"fgcltp": result, "cltp": ...})   # [Table], one row per variant
    probes.plots({"fgcltp": result}, folder)          # its PNGs, if any

It receives the frozen features of the (dataset, split) pairs it names or, where ``needs.model``, the
trained ``(model, params)`` with loaders of the run's batches and the tokenizer: never the training
loop. ``variant`` says whose encoder it evaluates: ``None``, every variant's (its result is stored
under its name in ``eval/<variant>.json``); a variant's name, that one's only (its result alone in
``eval/<name>.json``: ``transfer``, Table III, on fgcltp). The built-in evaluators
(``eval/evaluators.py``: ``probes``, ``regression``, ``zero_shot``, ``transfer``) are imported on the
first look-up; ``@register`` adds another.
"""

from __future__ import annotations

import abc
import dataclasses
import importlib
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

_BUILTIN = "fgcltp_jax.eval.evaluators"


@dataclasses.dataclass(frozen=True)
class Needs:
    features: tuple[tuple[str, str], ...] = ()
    """The (dataset, split) pairs whose frozen tactile features the evaluator reads."""
    model: bool = False
    """Whether it needs the trained ``(model, params)``, loaders and the tokenizer (zero-shot)."""
    text: bool = False
    """Whether it reads the text tower's alignment: a variant trained without a text loss
    (``touch_image``) has none to read and skips it."""

    @staticmethod
    def union(needs: Iterable[Needs]) -> Needs:
        needs = list(needs)
        return Needs(tuple(dict.fromkeys(k for n in needs for k in n.features)), any(n.model for n in needs), any(n.text for n in needs))


@dataclasses.dataclass(frozen=True)
class Inputs:
    """What an evaluator runs on: ``features[dataset, split]`` (the dict of ``eval.features.extract``)
    for the pairs it needs; the model fields only where ``needs.model``."""

    features: Mapping[tuple[str, str], Mapping[str, Any]]
    seed: int = 0
    model: Any = None
    params: Any = None
    loader: Callable[[str, str], Any] | None = None
    """``(dataset, split) -> loader`` of the run's (unshuffled, unaugmented) batches."""
    tokenizer: Any = None
    caption_style: str | None = None


@dataclasses.dataclass(frozen=True)
class Column:
    """A table column: its header and the function picking its value from one result."""

    header: str
    pick: Callable[[Mapping], Any]


def at(header: str, *path: str) -> Column:
    """A column whose value is ``result[path[0]][path[1]]...`` (None where a key is missing)."""

    def pick(result):
        for key in path:
            result = result.get(key) if isinstance(result, Mapping) else None
        return result

    return Column(header, pick)


@dataclasses.dataclass(frozen=True)
class Table:
    stem: str
    """File name in the report folder (``stem.md``, ``stem.csv``)."""
    title: str
    header: tuple[str, ...]
    rows: tuple[tuple, ...]

    @classmethod
    def build(cls, stem: str, title: str, labels: Sequence[str], columns: Sequence[Column],
              items: Iterable[tuple[Sequence, Mapping]]) -> Table:
        """One row per ``(label values, result)`` item: the labels, then every column's pick."""
        rows = tuple((*values, *(c.pick(result) for c in columns)) for values, result in items)
        return cls(stem, title, (*labels, *(c.header for c in columns)), rows)


class Evaluator(abc.ABC):
    """Subclass, set ``name`` and ``needs`` (and ``variant`` for one variant's encoder only), write
    ``run``; ``tables`` and ``plots`` get ``{variant: result}`` of the variants evaluated."""

    name: str = ""
    needs: Needs = Needs()
    variant: str | None = None

    @abc.abstractmethod
    def run(self, inputs: Inputs) -> dict:
        """The evaluation's JSON-able result on ``inputs``."""

    def run_many(self, inputs: Sequence[Inputs]) -> list[dict]:
        """``run`` of each of ``inputs`` (the rows of one variant's seeds, say), in order. An evaluator whose
        fits stack overrides it to fit every row's readouts by one program; each result is still its row's
        ``run`` (to float tolerance)."""
        return [self.run(one) for one in inputs]

    def tables(self, results: Mapping[str, dict]) -> list[Table]:
        return []

    def plots(self, results: Mapping[str, dict], out: Path) -> None:
        return None

    def intervals(self, results: Mapping[str, dict], reference: str) -> list[tuple[Table, dict]]:
        """Tables of intervals its tables' figures alone cannot give (the test-set bootstrap of
        ``eval.bootstrap``), against the ``reference`` variant, each with its numbers ``{variant:
        {column: {"mean", "low", "high", "apart"}}}``; none by default."""
        return []


_REGISTRY: dict[str, Evaluator] = {}


def register(cls: type[Evaluator]) -> type[Evaluator]:
    """Class decorator: add an instance of ``cls`` to the registry under ``cls.name``."""
    known = _REGISTRY.get(cls.name)
    if not cls.name or (known is not None and type(known).__qualname__ != cls.__qualname__):
        raise ValueError(f"evaluator name {cls.name!r} is empty or taken by {type(known).__qualname__}")
    _REGISTRY[cls.name] = cls()
    return cls


def names() -> tuple[str, ...]:
    """The registered evaluators, in registration order (the built-ins first)."""
    importlib.import_module(_BUILTIN)
    return tuple(_REGISTRY)


def get(name: str) -> Evaluator:
    if name not in names():
        raise KeyError(f"unknown evaluator {name!r}; registered: {', '.join(names())}")
    return _REGISTRY[name]
