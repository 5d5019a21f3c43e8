"""The 3D-TLA transformer: MiniLM over the prefix, an action expert over the suffix, as pi0's mixture.

Layer ``i`` of the mixture: the prefix (observation tokens) takes its Q, K, V from MiniLM layer ``i``,
the suffix (the noisy action chunk) from expert layer ``i``; one softmax runs over both, masked by
:func:`make_attn_mask` with ``ar_mask = [0] * prefix + [1] + [0] * (H - 1)``: the prefix never sees
the suffix, the suffix sees the prefix and is bidirectional within itself. Each stream keeps its own
output projection, norms and MLP: MiniLM stays post-LN as BERT, the expert is pre-LN with adaLN-Zero
(shift, scale, gate from ``c = swish(W2 swish(W1 posemb_sincos(t)))``, zero-initialised, so every
expert block starts as the identity). The expert has MiniLM's heads and head size, which is what
lets the two share one attention.

Because the prefix never attends to the suffix, its per-layer K, V do not depend on the action:
sampling computes them once (:meth:`MixtureTransformer.prefix_cache`) and runs only the suffix at
each Euler step (:meth:`MixtureTransformer.suffix_velocity`).

Parameter tree (``params`` of :class:`MixtureTransformer`)::

    backbone/layer_{i}/...   MiniLMEncoder's layer_{i} names, so text_minilm.load_minilm() weights load
    expert/{action_in, pos, time_mlp_in, time_mlp_out, final_modulation, action_out}
    expert/layer_{i}/{modulation, attention/{query, key, value, output}, mlp_in, mlp_out}

:class:`MiniLMEmbed` is MiniLMEncoder's embedding block (word + position + type, ``embeddings_ln``)
under the same names, for the language tokens of the prefix.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from fgcltp_jax.models.numeric_embedding import NumericExtendedEmbed
from fgcltp_jax.models.text_minilm import WORD_EMBEDDINGS, MiniLMConfig
from fgcltp_jax.policy.flow import posemb_sincos

EMBED_KEYS = (WORD_EMBEDDINGS, "position_embeddings", "token_type_embeddings", "embeddings_ln")
"""The top-level keys of MiniLMEncoder's params that form its embedding block."""

_NEG = float(jnp.finfo(jnp.float32).min)


def make_attn_mask(input_mask: jax.Array, ar_mask: jax.Array) -> jax.Array:
    """bool (B, N, N): ``attn[b, i, j]`` = query i may attend key j (openpi's, from big_vision).

    Tokens attend valid tokens whose cumulative ``ar_mask`` is smaller or equal to theirs, e.g.

      [[1 1 1 1 1 1]]: pure causal attention.

      [[0 0 0 1 1 1]]: prefix-lm attention. The first 3 tokens attend among themselves, the last 3
          causally. The first entry could also be a 1 without changing behaviour.

      [[1 0 1 0 1 0 0 1 0 0]]: causal attention between 4 blocks. Tokens of a block attend all
          previous blocks and all tokens of their own block.

    ``input_mask``: bool (B, N), False for padding. ``ar_mask``: bool (B, N) or (N,), True where
    previous tokens cannot depend on this one.
    """
    ar_mask = jnp.broadcast_to(ar_mask, input_mask.shape)
    cumsum = jnp.cumsum(ar_mask, axis=1)
    attn = cumsum[:, None, :] <= cumsum[:, :, None]
    valid = input_mask[:, None, :] * input_mask[:, :, None]
    return jnp.logical_and(attn, valid)


def suffix_ar_mask(prefix_len: int, horizon: int) -> jax.Array:
    """``[0] * prefix_len + [1] + [0] * (horizon - 1)``: one block for the prefix, one for the chunk."""
    return jnp.arange(prefix_len + horizon) == prefix_len


def attention(q: jax.Array, k: jax.Array, v: jax.Array, mask: jax.Array) -> jax.Array:
    """q (B, Q, h, d), k and v (B, K, h, d), mask bool (B, Q, K) -> (B, Q, h * d); logits in float32.

    A query with no key allowed (a padding query) gets uniform weights, not NaN; nothing reads it.
    """
    logits = jnp.einsum("bqhd,bkhd->bhqk", q, k).astype(jnp.float32) * q.shape[-1] ** -0.5
    probs = jax.nn.softmax(jnp.where(mask[:, None], logits, _NEG), axis=-1).astype(v.dtype)
    out = jnp.einsum("bhqk,bkhd->bqhd", probs, v)
    return out.reshape(*out.shape[:2], -1)


class _Attention(nn.Module):
    """``query, key, value`` (-> heads x head_dim) and ``output`` (-> width), split at the softmax."""

    heads: int
    head_dim: int
    width: int

    def setup(self):
        inner = self.heads * self.head_dim
        self.query, self.key, self.value = nn.Dense(inner), nn.Dense(inner), nn.Dense(inner)
        self.output = nn.Dense(self.width)

    def qkv(self, x: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        """(B, L, width) -> three (B, L, heads, head_dim)."""
        split = lambda t: t.reshape(*t.shape[:-1], self.heads, self.head_dim)  # noqa: E731
        return split(self.query(x)), split(self.key(x)), split(self.value(x))

    def __call__(self, ctx: jax.Array) -> jax.Array:
        return self.output(ctx)


def _head_dim(c: MiniLMConfig) -> int:
    if c.hidden_size % c.num_heads:
        raise ValueError(f"hidden_size {c.hidden_size} is not divisible by num_heads {c.num_heads}")
    return c.hidden_size // c.num_heads


class MiniLMEmbed(nn.Module):
    """MiniLMEncoder's embedding block: ids (B, L) -> (B, L, hidden), word + position + type, LayerNorm.

    Parameter names are MiniLMEncoder's (:data:`EMBED_KEYS`), so its params slice in unchanged.
    """

    config: MiniLMConfig

    @nn.compact
    def __call__(self, ids: jax.Array, token_type_ids: jax.Array | None = None) -> jax.Array:
        c = self.config
        ids = jnp.asarray(ids, jnp.int32)
        if token_type_ids is None:
            token_type_ids = jnp.zeros_like(ids)
        words = NumericExtendedEmbed(c.vocab_size, c.num_numeric, c.hidden_size, name=WORD_EMBEDDINGS)(ids)
        pos = nn.Embed(c.max_position, c.hidden_size, name="position_embeddings")(jnp.arange(ids.shape[-1]))
        types = nn.Embed(c.type_vocab_size, c.hidden_size, name="token_type_embeddings")(token_type_ids)
        return nn.LayerNorm(epsilon=c.layer_norm_eps, name="embeddings_ln")(words + pos + types)


class MiniLMLayer(nn.Module):
    """A post-LN BERT layer (MiniLMEncoder's ``BertLayer``) split at its attention: ``qkv``, then ``post``."""

    config: MiniLMConfig

    def setup(self):
        c = self.config
        self.attention = _Attention(c.num_heads, _head_dim(c), c.hidden_size)
        self.attention_ln = nn.LayerNorm(epsilon=c.layer_norm_eps)
        self.intermediate = nn.Dense(c.intermediate_size)
        self.output = nn.Dense(c.hidden_size)
        self.output_ln = nn.LayerNorm(epsilon=c.layer_norm_eps)

    def qkv(self, x: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        return self.attention.qkv(x)

    def post(self, x: jax.Array, ctx: jax.Array) -> jax.Array:
        """x (B, L, hidden), ctx (B, L, hidden) the attention's output before its projection."""
        x = self.attention_ln(x + self.attention(ctx))
        return self.output_ln(x + self.output(nn.gelu(self.intermediate(x), approximate=False)))


class MiniLMBackbone(nn.Module):
    """MiniLM's ``layer_{i}`` over embeddings (not ids): ``__call__(x (B, L, hidden), mask (B, L))``.

    ``__call__`` is the plain bidirectional encoder (MiniLMEncoder's hidden states at valid tokens);
    the mixture uses :meth:`layer` one at a time.
    """

    config: MiniLMConfig

    def setup(self):
        for i in range(self.config.num_layers):
            setattr(self, f"layer_{i}", MiniLMLayer(self.config))

    def layer(self, i: int) -> MiniLMLayer:
        return getattr(self, f"layer_{i}")

    def __call__(self, x: jax.Array, input_mask: jax.Array) -> jax.Array:
        mask = make_attn_mask(input_mask, jnp.zeros(x.shape[1], bool))
        for i in range(self.config.num_layers):
            layer = self.layer(i)
            x = layer.post(x, attention(*layer.qkv(x), mask))
        return x


@dataclasses.dataclass(frozen=True)
class ExpertConfig:
    width: int = 384
    heads: int = 12
    head_dim: int = 32
    mlp_dim: int = 1536
    layers: int = 6
    horizon: int = 16
    action_dim: int = 10
    layer_norm_eps: float = 1e-6


def _zero_dense(features: int) -> nn.Dense:
    return nn.Dense(features, kernel_init=nn.initializers.zeros, bias_init=nn.initializers.zeros)


def _modulate(x: jax.Array, shift: jax.Array, scale: jax.Array) -> jax.Array:
    return x * (1.0 + scale[:, None]) + shift[:, None]


class ExpertLayer(nn.Module):
    """Pre-LN block with adaLN-Zero: x (B, H, width), c (B, width). Zero-init modulation: identity at init."""

    config: ExpertConfig

    def setup(self):
        c = self.config
        self.modulation = _zero_dense(6 * c.width)  # shift, scale, gate for attention, then for the MLP
        self.attention = _Attention(c.heads, c.head_dim, c.width)
        self.mlp_in = nn.Dense(c.mlp_dim)
        self.mlp_out = nn.Dense(c.width)
        self.norm_1 = nn.LayerNorm(epsilon=c.layer_norm_eps, use_scale=False, use_bias=False)
        self.norm_2 = nn.LayerNorm(epsilon=c.layer_norm_eps, use_scale=False, use_bias=False)

    def _mod(self, c: jax.Array) -> list[jax.Array]:
        # Called by both halves of the block; under jit the repeated product is computed once.
        return jnp.split(self.modulation(c), 6, axis=-1)

    def qkv(self, x: jax.Array, c: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        shift, scale = self._mod(c)[:2]
        return self.attention.qkv(_modulate(self.norm_1(x), shift, scale))

    def post(self, x: jax.Array, ctx: jax.Array, c: jax.Array) -> jax.Array:
        _, _, gate_1, shift, scale, gate_2 = self._mod(c)
        x = x + gate_1[:, None] * self.attention(ctx)
        h = nn.gelu(self.mlp_in(_modulate(self.norm_2(x), shift, scale)), approximate=True)
        return x + gate_2[:, None] * self.mlp_out(h)


class ActionExpert(nn.Module):
    """The suffix stream: ``embed(x_t, t)``, ``layer(i)``, ``head(x, c) -> v (B, H, action_dim)``."""

    config: ExpertConfig

    def setup(self):
        c = self.config
        self.action_in = nn.Dense(c.width)
        self.pos = self.param("pos", nn.initializers.normal(0.02), (c.horizon, c.width))
        self.time_mlp_in = nn.Dense(c.width)
        self.time_mlp_out = nn.Dense(c.width)
        for i in range(c.layers):
            setattr(self, f"layer_{i}", ExpertLayer(c))
        self.final_modulation = _zero_dense(2 * c.width)
        self.final_norm = nn.LayerNorm(epsilon=c.layer_norm_eps, use_scale=False, use_bias=False)
        self.action_out = nn.Dense(c.action_dim)

    def layer(self, i: int) -> ExpertLayer:
        return getattr(self, f"layer_{i}")

    def embed(self, x_t: jax.Array, t: jax.Array) -> tuple[jax.Array, jax.Array]:
        """x_t (B, H, action_dim), t (B,) -> suffix tokens (B, H, width), condition c (B, width)."""
        t_emb = posemb_sincos(t, self.config.width, min_period=4e-3, max_period=4.0)
        c = nn.swish(self.time_mlp_out(nn.swish(self.time_mlp_in(t_emb))))
        return self.action_in(x_t) + self.pos, c

    def head(self, x: jax.Array, c: jax.Array) -> jax.Array:
        shift, scale = jnp.split(self.final_modulation(c), 2, axis=-1)
        return self.action_out(_modulate(self.final_norm(x), shift, scale))


class PrefixCache(NamedTuple):
    """Per-layer prefix keys and values, (layers, B, P, heads, head_dim) each, and the prefix mask (B, P)."""

    k: jax.Array
    v: jax.Array
    mask: jax.Array


class MixtureTransformer(nn.Module):
    """MiniLM (prefix) + action expert (suffix) sharing each layer's attention.

    ``__call__(prefix (B, P, hidden), prefix_mask (B, P), x_t (B, H, A), t (B,))`` -> ``(prefix_out
    (B, P, hidden), v (B, H, A))``: one joint forward, for training. ``prefix_cache`` then
    ``suffix_velocity`` give the same ``v`` with the prefix run once.
    """

    text: MiniLMConfig
    action: ExpertConfig

    def setup(self):
        if (self.action.heads, self.action.head_dim) != (self.text.num_heads, _head_dim(self.text)):
            raise ValueError("the expert's heads and head size must be MiniLM's: they share one attention")
        if self.action.layers != self.text.num_layers:
            raise ValueError(f"expert layers {self.action.layers} != MiniLM layers {self.text.num_layers}")
        self.backbone = MiniLMBackbone(self.text)
        self.expert = ActionExpert(self.action)

    def __call__(self, prefix: jax.Array, prefix_mask: jax.Array, x_t: jax.Array, t: jax.Array) -> tuple[jax.Array, jax.Array]:
        b, p = prefix_mask.shape
        xs, c = self.expert.embed(x_t, t)
        h = xs.shape[1]
        input_mask = jnp.concatenate([prefix_mask.astype(bool), jnp.ones((b, h), bool)], axis=1)
        mask = make_attn_mask(input_mask, suffix_ar_mask(p, h))
        cat = lambda a, s: jnp.concatenate([a, s], axis=1)  # noqa: E731
        xp = prefix
        for i in range(self.text.num_layers):
            bl, el = self.backbone.layer(i), self.expert.layer(i)
            (qp, kp, vp), (qs, ks, vs) = bl.qkv(xp), el.qkv(xs, c)
            ctx = attention(cat(qp, qs), cat(kp, ks), cat(vp, vs), mask)
            xp, xs = bl.post(xp, ctx[:, :p]), el.post(xs, ctx[:, p:], c)
        return xp, self.expert.head(xs, c)

    def prefix_cache(self, prefix: jax.Array, prefix_mask: jax.Array) -> PrefixCache:
        """prefix (B, P, hidden), prefix_mask (B, P) -> every layer's prefix K, V."""
        prefix_mask = prefix_mask.astype(bool)
        mask = make_attn_mask(prefix_mask, jnp.zeros(prefix.shape[1], bool))
        x, ks, vs = prefix, [], []
        for i in range(self.text.num_layers):
            layer = self.backbone.layer(i)
            q, k, v = layer.qkv(x)
            ks.append(k)
            vs.append(v)
            if i + 1 < self.text.num_layers:  # the last layer's output feeds nothing the suffix reads
                x = layer.post(x, attention(q, k, v, mask))
        return PrefixCache(jnp.stack(ks), jnp.stack(vs), prefix_mask)

    def suffix_velocity(self, cache: PrefixCache, x_t: jax.Array, t: jax.Array) -> jax.Array:
        """x_t (B, H, A), t (B,) -> v (B, H, A), attending to the cached prefix K, V."""
        b, p = cache.mask.shape
        xs, c = self.expert.embed(x_t, t)
        h = xs.shape[1]
        input_mask = jnp.concatenate([cache.mask, jnp.ones((b, h), bool)], axis=1)
        mask = make_attn_mask(input_mask, suffix_ar_mask(p, h))[:, p:]  # the suffix's rows
        for i in range(self.text.num_layers):
            layer = self.expert.layer(i)
            q, k, v = layer.qkv(xs, c)
            ctx = attention(q, jnp.concatenate([cache.k[i], k], axis=1), jnp.concatenate([cache.v[i], v], axis=1), mask)
            xs = layer.post(xs, ctx, c)
        return self.expert.head(xs, c)


def split_minilm(params: dict) -> tuple[dict, dict]:
    """MiniLMEncoder params -> (:class:`MiniLMEmbed` params, :class:`MiniLMBackbone` params)."""
    embed = {k: params[k] for k in EMBED_KEYS}
    layers = {k: v for k, v in params.items() if k.startswith("layer_")}
    return embed, layers


__all__ = [
    "EMBED_KEYS",
    "make_attn_mask",
    "suffix_ar_mask",
    "attention",
    "MiniLMEmbed",
    "MiniLMLayer",
    "MiniLMBackbone",
    "ExpertConfig",
    "ExpertLayer",
    "ActionExpert",
    "PrefixCache",
    "MixtureTransformer",
    "split_minilm",
]
