"""LoRA by parameter path: low-rank updates kept in a tree of their own, merged into the frozen
backbone's kernels at apply time.

Which kernels adapt is data, as the optimiser's freezing rules (``fgcltp_jax.train.optim``):
regexes fullmatched against the '/'-joined parameter path. For each matched (in, out) kernel W,
``lora[path] = (A (in, r) ~ N(0, 0.01^2), B (r, out) = 0)`` and the merged kernel is
``W + (alpha / r) A B``; B = 0 makes the adapted model start exactly at the backbone. Only the
LoRA tree trains, so the backbone's params need no freezing mask.
"""

from __future__ import annotations

import re
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from fgcltp_jax.train.optim import path_string

# Every kernel of a MiniLM-shaped (BERT) encoder layer, under any prefix (e.g. ``text/``).
MINILM_TARGETS: tuple[str, ...] = (
    r"(?:.*/)?layer_\d+/attention/(?:query|key|value|output)/kernel",
    r"(?:.*/)?layer_\d+/(?:intermediate|output)/kernel",
)
INIT_STD = 0.01

Lora = dict[str, tuple[jax.Array, jax.Array]]


def target_paths(params, targets: Sequence[str] = MINILM_TARGETS) -> list[str]:
    """The '/'-paths of ``params`` leaves that fullmatch any of ``targets``, in tree order."""
    compiled = [re.compile(t) for t in targets]
    paths = [path_string(p) for p, _ in jax.tree_util.tree_flatten_with_path(params)[0]]
    return [p for p in paths if any(c.fullmatch(p) for c in compiled)]


def init(key: jax.Array, params, rank: int, targets: Sequence[str] = MINILM_TARGETS) -> Lora:
    """``{path: (A (in, rank), B (rank, out))}`` for every matched kernel; A ~ N(0, INIT_STD^2), B = 0.
    Raises if nothing matches (a mistyped regex would otherwise adapt nothing silently)."""
    leaves = {path_string(p): x for p, x in jax.tree_util.tree_flatten_with_path(params)[0]}
    paths = target_paths(params, targets)
    if not paths:
        raise ValueError(f"no parameter path fullmatches the LoRA targets {tuple(targets)}")
    lora: Lora = {}
    for path, k in zip(paths, jax.random.split(key, len(paths))):
        w = leaves[path]
        if np.ndim(w) != 2:
            raise ValueError(f"LoRA needs 2-D kernels, {path} has shape {np.shape(w)}")
        d_in, d_out = np.shape(w)
        lora[path] = (INIT_STD * jax.random.normal(k, (d_in, rank), jnp.float32), jnp.zeros((rank, d_out), jnp.float32))
    return lora


def merge(params, lora: Lora, alpha: float, rank: int):
    """``params`` with ``W + (alpha / rank) A B`` at every path of ``lora`` (in W's dtype), others as is."""
    for path, (a, _) in lora.items():
        if a.shape[-1] != rank:
            raise ValueError(f"LoRA {path} has rank {a.shape[-1]}, merge was given rank {rank}")
    missing = set(lora) - {path_string(p) for p, _ in jax.tree_util.tree_flatten_with_path(params)[0]}
    if missing:
        raise ValueError(f"LoRA paths not in params: {sorted(missing)}")

    def one(path, w):
        name = path_string(path)
        if name not in lora:
            return w
        a, b = lora[name]
        delta = jnp.matmul(a, b, precision=jax.lax.Precision.HIGHEST)
        return (w + (alpha / rank) * delta).astype(w.dtype)

    return jax.tree_util.tree_map_with_path(one, params)


def count(lora: Lora) -> int:
    """Number of LoRA scalars, ``sum r (in + out)`` over the adapted kernels."""
    return int(sum(np.size(x) for x in jax.tree_util.tree_leaves(lora)))


__all__ = ["MINILM_TARGETS", "INIT_STD", "Lora", "target_paths", "init", "merge", "count"]
