"""A token embedding whose pretrained table stays frozen while the numeric tokens' rows train.

Ids ``< base_vocab`` index the pretrained table (param ``base``, frozen by the optimizer's mask, so
weight decay cannot move it either); ids ``>= base_vocab`` are the numeric tokens of
``text.numeric_tokens``, in that module's order, and index a separate table (param ``numeric``, the
only rows that train and take weight decay). Keeping them apart, rather than masking rows of one
table, makes "frozen" a property of the parameter path.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

BASE = "base"
NUMERIC = "numeric"


class NumericExtendedEmbed(nn.Module):
    base_vocab: int
    num_numeric: int
    features: int
    dtype: jnp.dtype = jnp.float32
    embedding_init: nn.initializers.Initializer = nn.initializers.normal(stddev=0.02)

    @nn.compact
    def __call__(self, ids: jax.Array) -> jax.Array:
        base = self.param(BASE, self.embedding_init, (self.base_vocab, self.features))
        numeric = self.param(NUMERIC, self.embedding_init, (self.num_numeric, self.features))
        is_numeric = ids >= self.base_vocab
        from_base = jnp.take(base, jnp.where(is_numeric, 0, ids), axis=0)
        from_numeric = jnp.take(numeric, jnp.clip(ids - self.base_vocab, 0, self.num_numeric - 1), axis=0)
        return jnp.where(is_numeric[..., None], from_numeric, from_base).astype(self.dtype)

    def attend(self, query: jax.Array) -> jax.Array:
        """Logits against every token (base then numeric), for decoding a position to a token."""
        base = self.get_variable("params", BASE)
        numeric = self.get_variable("params", NUMERIC)
        return query @ jnp.concatenate([base, numeric], axis=0).T
