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

``attention``: ``"xla"`` is the einsum form above (XLA fuses it; any device, any dtype); ``"cudnn"``
is cuDNN's fused kernel (``jax.nn.dot_product_attention``, GPU, bfloat16 only); ``"auto"`` takes cuDNN's
where it runs (a GPU backend, half-precision inputs) and XLA's elsewhere, so a config that names it
trains fast on a GPU and still runs, and restores, on a CPU: the kernel is chosen as the program is
traced, and the parameters are the same for all three. cuDNN has no backward
pass for odd sequence lengths (64 groups or patches plus CLS = 65 tokens), so the sequence is padded
to a multiple of 8 and the padded keys are masked by length: every real query sees exactly the keys
it had, and the padded query rows are dropped.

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
ATTENTION_FORMS = ("xla", "cudnn", "auto")
PAD_MULTIPLE = 8  # cuDNN trains even lengths only; 8 also keeps its tiles aligned


def gelu(x, form: str = "erf"):
    """GELU: ``"erf"`` exact (torch ``nn.GELU()``), ``"tanh"`` the tanh approximation."""
    check_gelu(form)
    return nn.gelu(x, approximate=form == "tanh")


def check_gelu(form: str) -> None:
    """A clear error for an unknown GELU form (config validation)."""
    if form not in GELU_FORMS:
        raise ValueError(f"unknown gelu form {form!r}; choose from {GELU_FORMS}")


def check_attention(form: str) -> None:
    """A clear error for an unknown attention form (config validation)."""
    if form not in ATTENTION_FORMS:
        raise ValueError(f"unknown attention form {form!r}; choose from {ATTENTION_FORMS}")


def attention_kernel(form: str, dtype, backend: str | None = None) -> str:
    """The kernel ``form`` runs as: ``"auto"`` is ``"cudnn"`` on a GPU backend for half-precision inputs,
    ``"xla"`` otherwise; the other forms are themselves. ``backend`` defaults to where the traced program
    goes: the ``jax.default_device`` in effect (a GPU run's initialisation on the host CPU, say), else
    the default backend."""
    check_attention(form)
    if form != "auto":
        return form
    if backend is None:
        device = jax.config.jax_default_device
        backend = device if isinstance(device, str) else device.platform if device is not None else jax.default_backend()
    return "cudnn" if backend == "gpu" and jnp.dtype(dtype) in (jnp.dtype(jnp.bfloat16), jnp.dtype(jnp.float16)) else "xla"


def attention(q: jax.Array, k: jax.Array, v: jax.Array, form: str = "xla") -> jax.Array:
    """Unmasked softmax attention of (..., L, heads, head) queries, keys and values; logits in float32
    (``"xla"``), cuDNN's fused kernel (``"cudnn"``) or whichever runs here (``"auto"``; module docstring)."""
    if attention_kernel(form, q.dtype) == "cudnn":
        return padded_attention(q, k, v, implementation="cudnn")
    scale = q.shape[-1] ** -0.5
    logits = jnp.einsum("...qhd,...khd->...hqk", q, k).astype(jnp.float32) * scale
    weights = jax.nn.softmax(logits, axis=-1).astype(v.dtype)
    return jnp.einsum("...hqk,...khd->...qhd", weights, v)


def padded_attention(q: jax.Array, k: jax.Array, v: jax.Array, implementation: str) -> jax.Array:
    """``jax.nn.dot_product_attention`` over (..., L, heads, head) arrays with L padded to a multiple of
    ``PAD_MULTIPLE``: the padded keys masked by length, the padded query rows sliced off."""
    lead, length = q.shape[:-3], q.shape[-3]
    q, k, v = (x.reshape(-1, *x.shape[-3:]) for x in (q, k, v))
    pad = -length % PAD_MULTIPLE
    lengths = None
    if pad:
        q, k, v = (jnp.pad(x, ((0, 0), (0, pad), (0, 0), (0, 0))) for x in (q, k, v))
        lengths = jnp.full((q.shape[0],), length, jnp.int32)
    out = jax.nn.dot_product_attention(q, k, v, key_value_seq_lengths=lengths, implementation=implementation)
    return out[:, :length].reshape(*lead, length, *out.shape[-2:])


class SelfAttention(nn.Module):
    width: int
    heads: int
    dtype: Any = jnp.float32
    form: str = "xla"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        if self.width % self.heads:
            raise ValueError(f"width {self.width} is not divisible by heads {self.heads}")
        head = self.width // self.heads
        qkv = nn.Dense(3 * self.width, dtype=self.dtype, name="qkv")(x)
        qkv = qkv.reshape(*x.shape[:-1], 3, self.heads, head)  # (..., L, 3, H, D), as timm
        out = attention(qkv[..., 0, :, :], qkv[..., 1, :, :], qkv[..., 2, :, :], self.form)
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
    attention: str = "xla"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        ln = lambda name: nn.LayerNorm(epsilon=self.layer_norm_eps, dtype=self.dtype, name=name)  # noqa: E731
        x = x + SelfAttention(self.width, self.heads, self.dtype, self.attention, name="attn")(ln("ln1")(x))
        return x + MLP(self.width, self.mlp_ratio * self.width, self.dtype, self.gelu, name="mlp")(ln("ln2")(x))
