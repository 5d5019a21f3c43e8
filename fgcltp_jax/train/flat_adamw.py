"""AdamW after global-norm clipping, computed on one vector per weight-decay group.

``optax.multi_transform(chain(clip_by_global_norm, adamw), set_to_zero)`` updates a tree leaf by leaf: a
network of a few hundred parameter arrays gets a few hundred small kernels for the moments, the clipping
norm and the decay, each launched by the host. Here the trainable leaves are raveled into two vectors (those
that decay and those that do not), so the moments, the norm and the update are a handful of operations
whatever the number of leaves; only the split back into the tree's shapes remains per leaf.

The arithmetic is optax's, operation for operation (``clip_by_global_norm``, ``scale_by_adam``,
``add_decayed_weights``, ``scale_by_learning_rate``): the same updates to float rounding (the norm's sum
runs in another order). Frozen leaves get an update of exactly zero and no moments. The state is
:class:`FlatAdamWState`, not optax's nested one, so a state of one layout cannot be restored into the other.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

GROUPS = ("decay", "no_decay")


class FlatAdamWState(NamedTuple):
    count: jax.Array  # int32 (): updates applied so far
    mu: dict[str, jax.Array]  # {group: (n,)} first moments of the group's trainable leaves, raveled in tree order
    nu: dict[str, jax.Array]  # {group: (n,)} second moments


def _groups(trainable, decay) -> dict[str, list[int]]:
    """Leaf indices (tree order) of each group; frozen leaves are in none."""
    flags = list(zip(jax.tree.leaves(trainable), jax.tree.leaves(decay)))
    return {"decay": [i for i, (t, d) in enumerate(flags) if t and d], "no_decay": [i for i, (t, d) in enumerate(flags) if t and not d]}


def _ravel(leaves: list, indices: list[int], dtype) -> jax.Array:
    if not indices:
        return jnp.zeros((0,), dtype)
    return jnp.concatenate([jnp.ravel(leaves[i]) for i in indices])


def flat_adamw(learning_rate: Callable[[jax.Array], jax.Array], trainable, decay, *, b1, b2, eps, weight_decay,
               clip_norm=None) -> optax.GradientTransformation:
    """The transformation for params shaped like ``trainable`` / ``decay`` (bool trees: whether a leaf
    trains, whether it takes weight decay). ``clip_norm``: the global-norm bound (None: no clipping); the
    numbers may be traced."""
    groups = _groups(trainable, decay)

    def _dtype(leaves):
        kinds = {jnp.result_type(leaves[i]) for g in GROUPS for i in groups[g]}
        if len(kinds) > 1:
            raise ValueError(f"the flat optimizer needs one dtype over the trainable parameters, got {sorted(map(str, kinds))}")
        return kinds.pop() if kinds else jnp.float32

    def init(params):
        leaves = jax.tree.leaves(params)
        dtype = _dtype(leaves)
        sizes = {g: int(sum(np.size(leaves[i]) for i in groups[g])) for g in GROUPS}
        zeros = {g: jnp.zeros((sizes[g],), dtype) for g in GROUPS}
        return FlatAdamWState(count=jnp.zeros([], jnp.int32), mu=zeros, nu=dict(zeros))

    def update(grads, state, params=None):
        if params is None:
            raise ValueError("flat_adamw needs params (its weight decay)")
        g_leaves, treedef = jax.tree.flatten(grads)
        p_leaves = jax.tree.leaves(params)
        dtype = _dtype(p_leaves)
        g = {k: _ravel(g_leaves, groups[k], dtype) for k in GROUPS}
        if clip_norm is not None:  # optax.clip_by_global_norm
            squared = sum(jnp.sum(v * v) for v in g.values())
            trigger = jnp.sqrt(squared) < clip_norm
            g_norm = jnp.sqrt(jnp.where(trigger, 1.0, squared))
            g = {k: jax.lax.select(trigger, v, (v / g_norm.astype(v.dtype)) * clip_norm) for k, v in g.items()}
        count_inc = optax.safe_increment(state.count)
        mu = {k: (1 - b1) * g[k] + b1 * state.mu[k] for k in GROUPS}
        nu = {k: (1 - b2) * (g[k] ** 2) + b2 * state.nu[k] for k in GROUPS}
        c1, c2 = 1 - b1 ** count_inc, 1 - b2 ** count_inc
        step_size = -learning_rate(state.count)  # optax's schedule reads the count before this update
        out = {}
        for k in GROUPS:
            u = (mu[k] / c1.astype(dtype)) / (jnp.sqrt(nu[k] / c2.astype(dtype)) + eps)
            if k == "decay":
                u = u + weight_decay * _ravel(p_leaves, groups[k], dtype)
            out[k] = jnp.asarray(step_size, dtype) * u
        updates = [jnp.zeros_like(p) for p in p_leaves]
        for k in GROUPS:
            offset = 0
            for i in groups[k]:
                n = int(np.size(p_leaves[i]))
                updates[i] = out[k][offset:offset + n].reshape(jnp.shape(p_leaves[i])).astype(jnp.result_type(p_leaves[i]))
                offset += n
        return jax.tree.unflatten(treedef, updates), FlatAdamWState(count=count_inc, mu=mu, nu=nu)

    return optax.GradientTransformation(init, update)


def flat_global_norm(grads, trainable) -> jax.Array:
    """The global norm of ``grads`` over the trainable leaves (as the clipping sees it), summed as one vector."""
    leaves = [g for g, t in zip(jax.tree.leaves(grads), jax.tree.leaves(trainable)) if t]
    if not leaves:
        return jnp.zeros([], jnp.float32)
    v = jnp.concatenate([jnp.ravel(x) for x in leaves])
    return jnp.sqrt(jnp.sum(v * v))
