"""train.packing: a pytree as one vector per dtype, exactly, on the host and in a trace."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fgcltp_jax.train.packing import Packing


def state(seeds: int = 3):
    rng = np.random.default_rng(0)
    return {"step": np.arange(seeds, dtype=np.int32), "key": rng.integers(0, 2**32, (seeds, 2), dtype=np.uint32),
            "params": {"w": rng.standard_normal((seeds, 4, 5)).astype(np.float32), "b": np.zeros((seeds, 5), np.float32),
                       "half": np.ones((seeds, 3), jnp.bfloat16)},
            "opt": [np.zeros((seeds,), np.int32), rng.standard_normal((seeds, 7)).astype(np.float32)]}


def same(a, b) -> bool:
    return jax.tree.structure(a) == jax.tree.structure(b) and all(
        np.asarray(x).dtype == np.asarray(y).dtype and np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def test_pack_and_unpack_are_exact_on_the_host_and_in_a_trace():
    tree = state()
    packing = Packing.of(tree, lead=1)
    packed = packing.pack(tree, np)
    assert {k: v.shape for k, v in packed.items()} == {"float32": (3, 20 + 5 + 7), "int32": (3, 2), "uint32": (3, 2), "bfloat16": (3, 3)}
    assert same(packing.unpack(packed, np), tree)

    @jax.jit
    def step(p):  # unpacked, changed and packed again inside one program
        t = packing.unpack(p)
        return packing.pack({**t, "step": t["step"] + 1, "params": {**t["params"], "w": 2 * t["params"]["w"]}})

    back = packing.unpack(jax.device_get(step(jax.device_put(packed))), np)
    want = {**tree, "step": tree["step"] + 1, "params": {**tree["params"], "w": 2 * tree["params"]["w"]}}
    assert same(back, want)
    assert hash(packing) == hash(Packing.of(state(), lead=1)) and packing == Packing.of(state(), lead=1)


def test_unpacked_the_tree_passes_as_it_is_with_the_same_checks():
    tree = state()
    packing = Packing.of(tree, lead=1, packed=False)
    assert packing.pack(tree, np) is tree and packing.unpack(tree, np) is tree and packing != Packing.of(tree, lead=1)
    with pytest.raises(ValueError, match="structure"):
        packing.pack({"step": np.zeros(3, np.int32)}, np)


def test_bad_input_is_named():
    packing = Packing.of(state(), lead=1)
    with pytest.raises(ValueError, match="structure"):
        packing.pack({"step": np.zeros(3, np.int32)}, np)
    with pytest.raises(ValueError, match=r"a leaf of shape \(2, 2\) where the packing has \(3, 2\)"):
        packing.pack(state(2), np)
    with pytest.raises(ValueError, match="packed float32 vector"):
        packing.unpack({**packing.pack(state(), np), "float32": np.zeros((3, 4), np.float32)}, np)
    with pytest.raises(ValueError, match="leading axes"):
        Packing.of({"a": np.zeros((3, 2)), "b": np.zeros((2, 2))}, lead=1)
    with pytest.raises(ValueError, match="key_data"):
        Packing.of({"k": jax.random.key(0)})
    with pytest.raises(ValueError, match="no arrays"):
        Packing.of({})
