"""The pre-LN transformer block shared by the point and image encoders (one copy, not two).

``x + attn(ln1(x))``, then ``x + mlp(ln2(x))``, as in PointBERT / ViT (timm ``Block``): bidirectional
multi-head self-attention (no mask: point groups and image patches are all real tokens), an MLP of
``mlp_ratio * width`` with GELU, no dropout. Attention logits and the softmax run in float32 whatever
``dtype`` is, so bfloat16 compute stays stable.

Two choices made for speed, neither changing the function's family:

* ``qkv`` is one ``width -> 3 * width`` projection, split as timm's ``Attention`` does (``(..., L, 3,
  heads, head)``): one wide matrix product instead of three narrow ones, and the layout a timm /
  PointBERT converter expects.
* ``gelu``: ``"erf"`` is the exact GELU of torch ``nn.GELU()`` (PointBERT, ViT; the default);
  ``"tanh"`` its tanh approximation (``nn.GELU(approximate="tanh")``, at most ~1e-3 apart), the form
  cuBLAS epilogues implement.

cuDNN's fused attention (``jax.nn.dot_product_attention(implementation="cudnn")``) is not used: jax
0.11.2 rejects these sequences on GPU (64 groups or patches plus CLS = 65 tokens), and attention is
a small part of the step anyway (kernel profile in docs/results.md).

Parameter tree of one block::

    ln1/{scale, bias}   attn/{qkv (width -> 3 width), out}/{kernel, bias}
    ln2/{scale, bias}   mlp/{fc1, fc2}/{kernel, bias}
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

GELU_FORMS = ("erf", "tanh")


def gelu(x, form: str = "erf"):
    """GELU: ``"erf"`` exact (torch ``nn.GELU()``), ``"tanh"`` the tanh approximation."""
    check_gelu(form)
    return nn.gelu(x, approximate=form == "tanh")


def check_gelu(form: str) -> None:
    """A clear error for an unknown GELU form (config validation)."""
    if form not in GELU_FORMS:
        raise ValueError(f"unknown gelu form {form!r}; choose from {GELU_FORMS}")


def attention(q: jax.Array, k: jax.Array, v: jax.Array) -> jax.Array:
    """Unmasked softmax attention of (..., L, heads, head) queries, keys and values; logits in float32."""
    scale = q.shape[-1] ** -0.5
    logits = jnp.einsum("...qhd,...khd->...hqk", q, k).astype(jnp.float32) * scale
    weights = jax.nn.softmax(logits, axis=-1).astype(v.dtype)
    return jnp.einsum("...hqk,...khd->...qhd", weights, v)


class SelfAttention(nn.Module):
    width: int
    heads: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        if self.width % self.heads:
            raise ValueError(f"width {self.width} is not divisible by heads {self.heads}")
        head = self.width // self.heads
        qkv = nn.Dense(3 * self.width, dtype=self.dtype, name="qkv")(x)
        qkv = qkv.reshape(*x.shape[:-1], 3, self.heads, head)  # (..., L, 3, H, D), as timm
        out = attention(qkv[..., 0, :, :], qkv[..., 1, :, :], qkv[..., 2, :, :])
        return nn.Dense(self.width, dtype=self.dtype, name="out")(out.reshape(x.shape))


class MLP(nn.Module):
    width: int
    hidden: int
    dtype: Any = jnp.float32
    gelu: str = "erf"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = gelu(nn.Dense(self.hidden, dtype=self.dtype, name="fc1")(x), self.gelu)
        return nn.Dense(self.width, dtype=self.dtype, name="fc2")(x)


class TransformerBlock(nn.Module):
    """Pre-LN residual block: ``(..., L, width) -> (..., L, width)``."""

    width: int
    heads: int
    mlp_ratio: int = 4
    layer_norm_eps: float = 1e-6
    dtype: Any = jnp.float32
    gelu: str = "erf"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        ln = lambda name: nn.LayerNorm(epsilon=self.layer_norm_eps, dtype=self.dtype, name=name)  # noqa: E731
        x = x + SelfAttention(self.width, self.heads, self.dtype, name="attn")(ln("ln1")(x))
        return x + MLP(self.width, self.mlp_ratio * self.width, self.dtype, self.gelu, name="mlp")(ln("ln2")(x))
