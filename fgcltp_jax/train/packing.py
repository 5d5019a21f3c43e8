"""A pytree of arrays packed into one vector per dtype, and back.

A jitted call pays host time for every array it takes and returns (a GPU's runtime tracks each buffer:
donation, allocation, its ready event), so a train state of a few hundred arrays costs more to pass than
its step costs to run. A step that takes the state packed (``Packing.pack``), unpacks it inside the
program (slices: no copy the step would not make) and packs what it returns passes a handful of arrays
instead. Packing is exact (a reshape and a concatenation); the same code packs on the host (numpy) and
inside a trace (``jax.numpy``).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np


def pack_by_default(choice: bool | None) -> bool:
    """A config's ``pack_state``: True or False as given; None packs unless the default backend is the CPU,
    where packing's copies cost more than the arrays save (docs/results.md)."""
    return jax.default_backend() != "cpu" if choice is None else choice


@dataclasses.dataclass(frozen=True)
class Packing:
    """Where each leaf of a tree of this structure lies in the packed vectors. ``lead`` leading axes are
    kept (a seed axis: packed arrays are ``(*lead, n)``); every leaf must share them. Hashable: a
    jitted function takes it as a static argument. ``packed=False``: the same checks, the tree passed as it is
    (where packing's copies cost more than the arrays it saves: XLA's CPU backend)."""

    treedef: Any
    leaves: tuple[tuple[str, tuple[int, ...], int], ...]  # per leaf: (dtype name, shape after the lead axes, offset)
    sizes: tuple[tuple[str, int], ...]  # per dtype: the packed length
    lead: tuple[int, ...]
    packed: bool = True

    @classmethod
    def of(cls, tree: Any, lead: int = 0, packed: bool = True) -> Packing:
        flat, treedef = jax.tree.flatten(tree)
        if not flat:
            raise ValueError("nothing to pack: the tree has no arrays")
        lead_shape = tuple(np.shape(flat[0])[:lead])
        offsets: dict[str, int] = {}
        leaves = []
        for i, x in enumerate(flat):
            dtype = x.dtype if hasattr(x, "dtype") else np.asarray(x).dtype
            if jax.dtypes.issubdtype(dtype, jax.dtypes.extended):
                raise ValueError(f"leaf {i} has dtype {dtype}: pack typed PRNG keys as jax.random.key_data")
            dtype = np.dtype(dtype)
            shape = tuple(np.shape(x))
            if shape[:lead] != lead_shape:
                raise ValueError(f"leaf {i} of shape {shape} lacks the leading axes {lead_shape} of the first")
            name = dtype.name
            leaves.append((name, shape[lead:], offsets.get(name, 0)))
            offsets[name] = offsets.get(name, 0) + int(np.prod(shape[lead:], dtype=np.int64))
        return cls(treedef, tuple(leaves), tuple(sorted(offsets.items())), lead_shape, packed)

    def pack(self, tree: Any, xp=jnp) -> dict[str, Any]:
        """``{dtype name: (*lead, n)}``; ``xp``: ``jax.numpy`` (traced or on device) or ``numpy`` (host)."""
        flat, treedef = jax.tree.flatten(tree)
        if treedef != self.treedef:
            raise ValueError(f"the tree's structure is not the packing's: {treedef} against {self.treedef}")
        parts: dict[str, list] = {name: [] for name, _ in self.sizes}
        n = len(self.lead)
        for x, (name, shape, _) in zip(flat, self.leaves):
            if tuple(np.shape(x)) != self.lead + shape:
                raise ValueError(f"a leaf of shape {np.shape(x)} where the packing has {self.lead + shape}")
            parts[name].append(xp.reshape(x, self.lead + (-1,)) if shape else xp.reshape(x, self.lead + (1,)))
        if not self.packed:
            return tree
        return {name: xp.concatenate(parts[name], axis=n) if len(parts[name]) > 1 else parts[name][0] for name in parts}

    def unpack(self, packed: dict[str, Any], xp=jnp) -> Any:
        """The tree back from ``pack``'s vectors (numpy views on the host, slices in a trace)."""
        if not self.packed:
            return packed
        for name, size in self.sizes:
            if name not in packed or tuple(np.shape(packed[name])) != self.lead + (size,):
                got = None if name not in packed else np.shape(packed[name])
                raise ValueError(f"packed {name} vector of shape {got}, the packing's is {self.lead + (size,)}")
        leaves = []
        for name, shape, offset in self.leaves:
            size = int(np.prod(shape, dtype=np.int64))
            leaves.append(xp.reshape(packed[name][..., offset:offset + size], self.lead + shape))
        return jax.tree.unflatten(self.treedef, leaves)
