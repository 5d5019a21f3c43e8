"""CLIP text transformer (Flax Linen), numerically matching ``transformers.CLIPTextModel`` / open_clip.

Architecture (OpenAI CLIP text tower, as in HF ``CLIPTextModel`` and open_clip's ``TextTransformer``):
token embedding + learned positional embedding, ``num_layers`` pre-LN residual blocks
(``x + attn(ln1(x))``, ``x + mlp(ln2(x))``) with causal self-attention, final LayerNorm, pooling at
the end-of-text position, and optionally a bias-free linear projection
(``CLIPTextModelWithProjection.text_projection``).

Differences from the PyTorch towers, all deliberate:

* The word embedding is :class:`~fgcltp_jax.models.numeric_embedding.NumericExtendedEmbed`: ids
  ``< vocab_size`` read the pretrained table (param ``token_embedding/base``, meant to stay frozen),
  ids ``vocab_size + i`` read row ``i`` of the numeric-token table (param ``token_embedding/numeric``,
  ``i`` = ``text.numeric_tokens.token_index``), which trains.
* Pooling. OpenAI / open_clip (and HF before PR #24773) pool at ``argmax(input_ids)``, which is the
  EOT position only while EOT (49407) is the largest id. Our numeric tokens have ids > EOT, so that
  rule would pool at a numeric token. Here the pooled position is

  - with ``attention_mask`` given: the LAST attended position of each row (the tokenizer's mask
    covers SOT ... EOT, so this is the EOT; it also works when the pad id equals the EOT id);
  - otherwise: the FIRST position whose id is ``eos_token_id`` (HF's current rule); a row without
    any EOT pools at its last position (HF would pick position 0).

  For ordinary CLIP inputs (EOT present and the largest id) all these rules agree, so the outputs
  equal HF's and open_clip's.
* Attention mask: the causal mask is AND-ed with the key padding mask (``attention_mask`` 1 = keep).
  A query row with no visible key (only possible with left padding) gets uniform weights, as with
  HF's additive ``finfo.min`` mask; such rows are padding and never pooled.
* No dropout (CLIP's text tower uses none).

Parameter tree (``convert_clip_text_state_dict`` in ``clip_convert`` builds it from HF or open_clip
weights)::

    token_embedding/{base, numeric}            (vocab, width), (num_numeric, width)
    position_embedding                         (max_position, width)
    layers_{i}/layer_norm1/{scale, bias}
    layers_{i}/self_attn/{q_proj, k_proj, v_proj, out_proj}/{kernel, bias}   kernel (in, out)
    layers_{i}/layer_norm2/{scale, bias}
    layers_{i}/mlp/{fc1, fc2}/{kernel, bias}
    final_layer_norm/{scale, bias}
    text_projection/kernel                     (width, projection_dim), only if projection_dim
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from fgcltp_jax.text import numeric_tokens
from fgcltp_jax.models.numeric_embedding import NumericExtendedEmbed

ACTIVATIONS = ("quick_gelu", "gelu")


def _num_numeric_default() -> int:
    return len(numeric_tokens.all_tokens())


@dataclasses.dataclass(frozen=True)
class CLIPTextConfig:
    vocab_size: int = 49408
    hidden_size: int = 512
    num_layers: int = 12
    num_heads: int = 8
    intermediate_size: int = 2048
    max_position: int = 77
    eos_token_id: int = 49407
    layer_norm_eps: float = 1e-5
    hidden_act: str = "quick_gelu"  # OpenAI weights: quick_gelu; most LAION open_clip models: gelu
    projection_dim: int | None = 512
    num_numeric: int = dataclasses.field(default_factory=_num_numeric_default)

    def __post_init__(self):
        if self.hidden_act not in ACTIVATIONS:
            raise ValueError(f"hidden_act must be one of {ACTIVATIONS}, got {self.hidden_act!r}")
        if self.hidden_size % self.num_heads:
            raise ValueError(f"hidden_size {self.hidden_size} is not divisible by num_heads {self.num_heads}")
        if self.num_numeric < 1:
            raise ValueError("num_numeric must be >= 1")

    @property
    def head_dim(self) -> int:
        return self.hidden_size // self.num_heads

    def numeric_id(self, index: int) -> int:
        """Token id of numeric token ``index`` (its row in ``text.numeric_tokens.all_tokens()``)."""
        if not 0 <= index < self.num_numeric:
            raise ValueError(f"numeric index {index} out of range [0, {self.num_numeric})")
        return self.vocab_size + index


def vit_b_32_text(**overrides) -> CLIPTextConfig:
    """OpenAI CLIP ViT-B/32 (also B/16) text tower: width 512, 12 layers, 8 heads, 77 tokens, proj 512."""
    return dataclasses.replace(CLIPTextConfig(), **overrides)


def tiny(**overrides) -> CLIPTextConfig:
    """A small tower for tests: vocab 100 (EOT = 99), width 32, 2 layers, 4 heads, 16 tokens, proj 16."""
    base = CLIPTextConfig(
        vocab_size=100,
        hidden_size=32,
        num_layers=2,
        num_heads=4,
        intermediate_size=64,
        max_position=16,
        eos_token_id=99,
        projection_dim=16,
    )
    return dataclasses.replace(base, **overrides)


def _activation(name: str):
    if name == "quick_gelu":
        return lambda x: x * jax.nn.sigmoid(1.702 * x)
    if name == "gelu":
        return lambda x: jax.nn.gelu(x, approximate=False)  # torch nn.GELU() / HF "gelu": exact erf form
    raise ValueError(f"unknown activation {name!r}")


class CLIPTextOutput(NamedTuple):
    last_hidden_state: jax.Array  # (batch, length, width), after the final LayerNorm
    pooler_output: jax.Array  # (batch, width), hidden state at the pooled (EOT) position
    text_embeds: jax.Array | None  # (batch, projection_dim), or None without a projection
    pool_positions: jax.Array  # (batch,) int32, the pooled position of each row


class CLIPAttention(nn.Module):
    config: CLIPTextConfig
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, mask: jax.Array) -> jax.Array:
        cfg = self.config
        b, n, _ = x.shape
        dense = lambda name: nn.Dense(cfg.hidden_size, dtype=self.dtype, name=name)  # noqa: E731
        split = lambda t: t.reshape(b, n, cfg.num_heads, cfg.head_dim)  # noqa: E731
        q = split(dense("q_proj")(x))
        k = split(dense("k_proj")(x))
        v = split(dense("v_proj")(x))
        logits = jnp.einsum("bqhd,bkhd->bhqk", q, k).astype(jnp.float32) * (cfg.head_dim**-0.5)
        logits = jnp.where(mask, logits, jnp.finfo(jnp.float32).min)
        weights = jax.nn.softmax(logits, axis=-1).astype(v.dtype)
        out = jnp.einsum("bhqk,bkhd->bqhd", weights, v).reshape(b, n, cfg.hidden_size)
        return dense("out_proj")(out)


class CLIPMLP(nn.Module):
    config: CLIPTextConfig
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        cfg = self.config
        x = nn.Dense(cfg.intermediate_size, dtype=self.dtype, name="fc1")(x)
        x = _activation(cfg.hidden_act)(x)
        return nn.Dense(cfg.hidden_size, dtype=self.dtype, name="fc2")(x)


class CLIPEncoderLayer(nn.Module):
    config: CLIPTextConfig
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, mask: jax.Array) -> jax.Array:
        eps = self.config.layer_norm_eps
        h = nn.LayerNorm(epsilon=eps, dtype=self.dtype, name="layer_norm1")(x)
        x = x + CLIPAttention(self.config, self.dtype, name="self_attn")(h, mask)
        h = nn.LayerNorm(epsilon=eps, dtype=self.dtype, name="layer_norm2")(x)
        return x + CLIPMLP(self.config, self.dtype, name="mlp")(h)


def pool_positions(input_ids: jax.Array, eos_token_id: int, attention_mask: jax.Array | None = None) -> jax.Array:
    """The pooled position of each row: last attended position if a mask is given, else first EOT.

    Rows without an EOT (and no mask) or with an all-zero mask pool at the last position.
    """
    n = input_ids.shape[-1]
    if attention_mask is not None:
        keep = attention_mask.astype(bool)
        pos = n - 1 - jnp.argmax(keep[..., ::-1], axis=-1)  # all-False -> argmax 0 -> n - 1
    else:
        is_eos = input_ids == eos_token_id
        pos = jnp.where(is_eos.any(axis=-1), jnp.argmax(is_eos, axis=-1), n - 1)
    return pos.astype(jnp.int32)


class CLIPTextTransformer(nn.Module):
    """``CLIPTextModel`` (``projection_dim=None``) or ``CLIPTextModelWithProjection`` in Flax."""

    config: CLIPTextConfig
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, input_ids: jax.Array, attention_mask: jax.Array | None = None) -> CLIPTextOutput:
        """``input_ids`` (batch, length) int, length <= max_position; ``attention_mask`` 1 = real token."""
        cfg = self.config
        input_ids = jnp.asarray(input_ids)
        if input_ids.ndim != 2:
            raise ValueError(f"input_ids must be (batch, length), got shape {input_ids.shape}")
        n = input_ids.shape[1]
        if n > cfg.max_position:
            raise ValueError(f"sequence length {n} exceeds max_position {cfg.max_position}")

        tok = NumericExtendedEmbed(
            base_vocab=cfg.vocab_size,
            num_numeric=cfg.num_numeric,
            features=cfg.hidden_size,
            dtype=self.dtype,
            name="token_embedding",
        )
        pos_table = self.param("position_embedding", nn.initializers.normal(0.01), (cfg.max_position, cfg.hidden_size))
        x = tok(input_ids) + pos_table[:n].astype(self.dtype)

        mask = jnp.tril(jnp.ones((n, n), dtype=bool))[None, None]  # (1, 1, q, k)
        if attention_mask is not None:
            attention_mask = jnp.asarray(attention_mask)
            if attention_mask.shape != input_ids.shape:
                raise ValueError(f"attention_mask shape {attention_mask.shape} != input_ids shape {input_ids.shape}")
            mask = mask & attention_mask.astype(bool)[:, None, None, :]

        for i in range(cfg.num_layers):
            x = CLIPEncoderLayer(cfg, self.dtype, name=f"layers_{i}")(x, mask)
        x = nn.LayerNorm(epsilon=cfg.layer_norm_eps, dtype=self.dtype, name="final_layer_norm")(x)

        pos = pool_positions(input_ids, cfg.eos_token_id, attention_mask)
        pooled = jnp.take_along_axis(x, pos[:, None, None], axis=1)[:, 0]
        embeds = None
        if cfg.projection_dim is not None:
            embeds = nn.Dense(cfg.projection_dim, use_bias=False, dtype=self.dtype, name="text_projection")(pooled)
        return CLIPTextOutput(last_hidden_state=x, pooler_output=pooled, text_embeds=embeds, pool_positions=pos)


def init_params(config: CLIPTextConfig, rng: jax.Array | int = 0, length: int | None = None) -> dict:
    """Random parameters (the ``params`` collection) for ``CLIPTextTransformer(config)``."""
    if isinstance(rng, int):
        rng = jax.random.PRNGKey(rng)
    ids = jnp.zeros((1, length or config.max_position), dtype=jnp.int32)
    return CLIPTextTransformer(config).init(rng, ids)["params"]
