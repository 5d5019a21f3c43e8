"""Discrete numeric tokens (paper IV-B): continuous contact attributes as single vocabulary entries.

One vocabulary, fixed order, for the whole project (tokenizer, text towers, descriptions, decoding):

========== ======================= ============ ========================= ==========================
kind       token                   range        step                      value
========== ======================= ============ ========================= ==========================
depth      ``<depth_2.1>``         0.0-4.0 mm   0.1 mm (41 tokens)        contact depth, mm
area       ``<area_0.21>``         0.01-1.00    0.01 (100 tokens)         contact area, face fraction
principal  ``<principal_90>``      0-355 deg    5 deg (72 tokens)         principal axis
slide      ``<slide_135>``         0-355 deg    5 deg (72 tokens)         slide (shear) direction
pos_x      ``<pos_x_0.45>``        0.00-1.00    0.05 (21 tokens)          contact centre, u / width
pos_y      ``<pos_y_0.60>``        0.00-1.00    0.05 (21 tokens)          contact centre, v / height
========== ======================= ============ ========================= ==========================

* Values map to the nearest bin. Out of range: linear kinds clamp to the nearest end (a 4.3 mm press
  is ``<depth_4.0>``; an area of 0.004 is ``<area_0.01>``); angles wrap modulo 360 (so 360 and 0 are
  ``<principal_0>``). NaN or infinite values raise ValueError: an invalid label has no token.
* Principal axes have no sign and live in [0, 180) (``data.labels``), so only ``<principal_0>`` to
  ``<principal_175>`` occur in descriptions; the vocabulary keeps the paper's 0-360 range.
* Positions are normalised tactile-image coordinates (u right, v down; ``data.labels.position_px``
  divided by the image size), so the tokens mean the same on every sensor.
* Tokens are lower-case, so lower-casing tokenizers leave them intact.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import re


@dataclasses.dataclass(frozen=True)
class NumericKind:
    name: str
    low: float
    high: float
    step: float
    decimals: int
    circular: bool
    words: str  # how the value reads in plain words, for initialising the token's embedding

    @property
    def count(self) -> int:
        return int(round((self.high - self.low) / self.step)) + 1

    def values(self) -> tuple[float, ...]:
        return tuple(round(self.low + i * self.step, self.decimals) for i in range(self.count))

    def index(self, value: float) -> int:
        value = float(value)
        if not math.isfinite(value):
            raise ValueError(f"{self.name} value {value} is not finite: invalid labels have no numeric token")
        if self.circular:
            return int(round((value % 360.0) / self.step)) % self.count
        i = int(round((value - self.low) / self.step))
        return min(max(i, 0), self.count - 1)

    def format(self, value: float) -> str:
        return f"{value:.{self.decimals}f}"


KINDS: dict[str, NumericKind] = {
    k.name: k
    for k in (
        NumericKind("depth", 0.0, 4.0, 0.1, 1, False, "depth {} mm"),
        NumericKind("area", 0.01, 1.0, 0.01, 2, False, "area {} of the surface"),
        NumericKind("principal", 0.0, 355.0, 5.0, 0, True, "axis {} degrees"),
        NumericKind("slide", 0.0, 355.0, 5.0, 0, True, "direction {} degrees"),
        NumericKind("pos_x", 0.0, 1.0, 0.05, 2, False, "horizontal position {}"),
        NumericKind("pos_y", 0.0, 1.0, 0.05, 2, False, "vertical position {}"),
    )
}

_TOKEN = re.compile(r"^<(depth|area|principal|slide|pos_x|pos_y)_(-?[0-9]+(?:\.[0-9]+)?)>$")


def _kind(name: str) -> NumericKind:
    try:
        return KINDS[name]
    except KeyError:
        raise KeyError(f"unknown numeric kind {name!r}; known: {', '.join(KINDS)}") from None


def token(kind: str, value: float) -> str:
    """The token of ``value`` (nearest bin; the module's out-of-range rule)."""
    k = _kind(kind)
    return f"<{k.name}_{k.format(k.values()[k.index(value)])}>"


def value(tok: str) -> tuple[str, float]:
    """(kind, bin value) of a token; ValueError for anything that is not one of ours."""
    m = _TOKEN.match(tok)
    if m is None or tok not in _token_ids():
        raise ValueError(f"{tok!r} is not a numeric token (e.g. {token('depth', 2.1)}, {token('area', 0.21)})")
    return m.group(1), float(m.group(2))


@functools.lru_cache(maxsize=1)
def all_tokens() -> tuple[str, ...]:
    """Every numeric token, in the project's fixed order (kind by kind, ascending)."""
    return tuple(f"<{k.name}_{k.format(v)}>" for k in KINDS.values() for v in k.values())


@functools.lru_cache(maxsize=1)
def _token_ids() -> dict[str, int]:
    return {t: i for i, t in enumerate(all_tokens())}


def token_index(tok: str) -> int:
    """Position of ``tok`` in ``all_tokens()`` (the row of the trainable numeric embedding table)."""
    try:
        return _token_ids()[tok]
    except KeyError:
        raise ValueError(f"{tok!r} is not a numeric token") from None


def words(tok: str) -> str:
    """The token in plain words (``<depth_2.1>`` -> "depth 2.1 mm"): its embedding starts as their mean."""
    kind, v = value(tok)
    k = KINDS[kind]
    return k.words.format(k.format(v))


def kind_tokens(kind: str) -> tuple[str, ...]:
    k = _kind(kind)
    return tuple(f"<{k.name}_{k.format(v)}>" for v in k.values())


_OF_A_KIND = re.compile(r"^<(depth|area|principal|slide|pos_x|pos_y)_([^<>\s]+)>$")


def span(kind: str) -> str:
    """The valid tokens of ``kind`` in words, for error messages (``<depth_0.0>`` to ``<depth_4.0>`` by 0.1)."""
    k = _kind(kind)
    first, last = kind_tokens(kind)[0], kind_tokens(kind)[-1]
    return f"{first} to {last} by {k.format(k.step)}" + (" (angles wrap modulo 360)" if k.circular else "")


def nearest(tok: str) -> str:
    """The vocabulary token nearest a ``<kind_value>`` string of one of our kinds (case-insensitive;
    ``<depth_9.9>`` -> ``<depth_4.0>``, ``<depth_2.10>`` -> ``<depth_2.1>``): the module's rule for
    out-of-range values. ValueError naming the string when its kind is not ours or its value is not
    a finite number."""
    m = _OF_A_KIND.match(tok.lower())
    if m is None:
        raise ValueError(f"{tok!r} is not of a numeric kind ({', '.join(KINDS)})")
    try:
        v = float(m.group(2))
    except ValueError:
        v = math.nan
    if not math.isfinite(v):
        raise ValueError(f"{tok!r}: {m.group(2)!r} is not a finite number; {m.group(1)} tokens run {span(m.group(1))}")
    return token(m.group(1), v)
