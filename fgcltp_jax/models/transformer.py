"""The pre-LN transformer block shared by the point and image encoders (one copy, not two).

``x + attn(ln1(x))``, then ``x + mlp(ln2(x))``, as in PointBERT / ViT (timm ``Block``): bidirectional
multi-head self-attention (no mask: point groups and image patches are all real tokens), an MLP of
``mlp_ratio * width`` with exact-erf GELU (torch ``nn.GELU()``), no dropout. Attention logits and the
softmax run in float32 whatever ``dtype`` is, so bfloat16 compute stays stable.

Parameter tree of one block::

    ln1/{scale, bias}   attn/{query, key, value, out}/{kernel, bias}
    ln2/{scale, bias}   mlp/{fc1, fc2}/{kernel, bias}
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp


def gelu(x):
    """Exact-erf GELU (torch ``nn.GELU()``), the activation of PointBERT and ViT."""
    return nn.gelu(x, approximate=False)


class SelfAttention(nn.Module):
    width: int
    heads: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        if self.width % self.heads:
            raise ValueError(f"width {self.width} is not divisible by heads {self.heads}")
        head = self.width // self.heads
        dense = lambda name: nn.Dense(self.width, dtype=self.dtype, name=name)  # noqa: E731
        split = lambda t: t.reshape(*t.shape[:-1], self.heads, head)  # noqa: E731  (..., L, H, D)
        q, k, v = split(dense("query")(x)), split(dense("key")(x)), split(dense("value")(x))
        logits = jnp.einsum("...qhd,...khd->...hqk", q, k).astype(jnp.float32) * (head**-0.5)
        weights = jax.nn.softmax(logits, axis=-1).astype(v.dtype)
        out = jnp.einsum("...hqk,...khd->...qhd", weights, v).reshape(x.shape)
        return dense("out")(out)


class MLP(nn.Module):
    width: int
    hidden: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = gelu(nn.Dense(self.hidden, dtype=self.dtype, name="fc1")(x))
        return nn.Dense(self.width, dtype=self.dtype, name="fc2")(x)


class TransformerBlock(nn.Module):
    """Pre-LN residual block: ``(..., L, width) -> (..., L, width)``."""

    width: int
    heads: int
    mlp_ratio: int = 4
    layer_norm_eps: float = 1e-6
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        ln = lambda name: nn.LayerNorm(epsilon=self.layer_norm_eps, dtype=self.dtype, name=name)  # noqa: E731
        x = x + SelfAttention(self.width, self.heads, self.dtype, name="attn")(ln("ln1")(x))
        return x + MLP(self.width, self.mlp_ratio * self.width, self.dtype, name="mlp")(ln("ln2")(x))
