"""Array sizes padded to a few size classes, so jitted functions compile once per class rather than
once per batch, split or class count (XLA compiles a program per input shape)."""

from __future__ import annotations

import numpy as np

LARGE = 1024
"""Above this, sizes round up to a multiple of it (padding then wastes under a factor 2)."""


def padded_size(n: int, floor: int = 8) -> int:
    """The size an axis of ``n`` is padded to: the power of two >= ``n`` (at least ``floor``) up to
    ``LARGE``, a multiple of ``LARGE`` above."""
    n = int(n)
    if n < 0:
        raise ValueError(f"padded_size: a size must be >= 0, got {n}")
    if n > LARGE:
        return -(-n // LARGE) * LARGE
    return max(int(floor), 1 << max(n - 1, 0).bit_length())


def pad_rows(array: np.ndarray, size: int) -> np.ndarray:
    """``array`` with its first axis grown to ``size`` by repeating its last row (real values, so a
    padded row takes the same path through the kernel as a real one; slice it off after)."""
    array = np.asarray(array)
    if size < len(array):
        raise ValueError(f"pad_rows: cannot pad {len(array)} rows down to {size}")
    if size == len(array):
        return array
    if len(array) == 0:
        raise ValueError("pad_rows: an empty array has no row to repeat")
    return np.concatenate([array, np.repeat(array[-1:], size - len(array), axis=0)])
