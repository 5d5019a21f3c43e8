"""Per-dimension action / state normalisers fitted on the training demonstrations.

Every kind is one affine map per dim, ``z = (x - offset) / scale``, ``x = z * scale + offset``:

* ``"quantile"`` (openpi, pi0.5): [q01, q99] -> [-1, 1]; values outside go past +-1 (no clip).
* ``"minmax"`` (Diffusion Policy): [min, max] -> [-1, 1].
* ``"meanstd"`` (ACT): (x - mean) / max(std, 1e-2), std unbiased as torch's ``std()``.

A dim whose spread (q99 - q01, max - min; max - min for meanstd) is below 1e-6, e.g. a gripper
that never moves in the data, encodes to exactly 0 and decodes to its constant, instead of
dividing by ~0. Quantiles are exact (``np.quantile``, linear), not openpi's histogram estimate.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

KINDS = ("quantile", "minmax", "meanstd")
CONSTANT_RANGE = 1e-6
MIN_STD = 1e-2


@dataclasses.dataclass(frozen=True, eq=False)
class Normalizer:
    """``offset``, ``scale``: (D,) float32; ``scale`` is 0 on constant dims. ``encode``/``decode``
    take (..., D) numpy or jax arrays and use only arithmetic, so they trace under jit."""

    kind: str
    offset: np.ndarray
    scale: np.ndarray

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"unknown normaliser kind {self.kind!r}; choose from {KINDS}")
        object.__setattr__(self, "offset", np.asarray(self.offset, np.float32))
        object.__setattr__(self, "scale", np.asarray(self.scale, np.float32))
        if self.offset.shape != self.scale.shape or self.offset.ndim != 1:
            raise ValueError(f"offset {self.offset.shape} and scale {self.scale.shape} must be the same (D,)")

    @property
    def inv_scale(self) -> np.ndarray:
        # 0 on constant dims, so their code is exactly 0 with no division by zero.
        safe = np.where(self.scale > 0, self.scale, 1.0)
        return np.where(self.scale > 0, 1.0 / safe, 0.0).astype(np.float32)

    def encode(self, x):
        return (x - self.offset) * self.inv_scale

    def decode(self, z):
        return z * self.scale + self.offset

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "offset": self.offset.tolist(), "scale": self.scale.tolist()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Normalizer":
        return cls(d["kind"], np.asarray(d["offset"], np.float32), np.asarray(d["scale"], np.float32))


def fit(data: np.ndarray, kind: str) -> Normalizer:
    """The ``kind`` normaliser of ``data`` (..., D), statistics over all leading axes."""
    if kind not in KINDS:
        raise ValueError(f"unknown normaliser kind {kind!r}; choose from {KINDS}")
    x = np.asarray(data, np.float64)
    x = x.reshape(-1, x.shape[-1])
    bad = ~np.isfinite(x).all(axis=0)
    if bad.any():
        raise ValueError(f"normaliser fitting data has NaN/inf in dims {np.flatnonzero(bad).tolist()}")
    if x.shape[0] < (2 if kind == "meanstd" else 1):
        raise ValueError(f"{kind} normaliser needs more rows, got {x.shape[0]}")
    if kind == "meanstd":
        lo, hi = x.min(axis=0), x.max(axis=0)
        offset, scale = x.mean(axis=0), np.maximum(x.std(axis=0, ddof=1), MIN_STD)
    else:
        lo, hi = np.quantile(x, [0.01, 0.99], axis=0) if kind == "quantile" else (x.min(axis=0), x.max(axis=0))
        offset, scale = (lo + hi) / 2, (hi - lo) / 2
    return Normalizer(kind, offset, np.where(hi - lo < CONSTANT_RANGE, 0.0, scale))


__all__ = ["KINDS", "Normalizer", "fit"]
