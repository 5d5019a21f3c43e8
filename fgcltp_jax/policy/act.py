"""ACT (Zhao et al. 2023): a CVAE over action chunks with DETR's transformer, on this project's
observations; ACT+T adds the frozen FG-CLTP touch features as two more tokens.

* CVAE encoder (training only): [CLS, proprio, action_1..chunk] + fixed 1D sine positions through
  ``vae_layers`` encoder layers; the CLS output gives mu and logvar of the style latent z. At test
  (no actions) z = 0, as the original.
* Main encoder over [z, proprio, (touch x 2), image tokens]: the trunk's feature map (8 x 8) -> 1x1
  conv to ``width``, one token per cell with DETR's normalised 2D sine positions; the leading tokens
  get learned positions.
* Decoder: ``chunk`` learned queries cross-attending to the memory, then a Linear to the action.
  One decoder layer by default: the original builds 7 but returns only the first layer's output
  (LeRobot's ACT uses one for that reason).

Layers are DETR's post-norm ones: positions are added to queries and keys at every layer, never to
values; ReLU feed-forward; dropout on attention weights, inside the feed-forward and on each branch.
The original's padding head (``is_pad_head``) is left out: nothing here reads it.

An observation is a dict as 3D-TLA's (``tla.py``): ``image`` (B, 16, 16) depth in [0, 1], ``proprio``
(B, P) normalised, ``touch`` (B, 2, F) (read only with ``use_touch``). Any leading batch shape works in
place of B, so the model vmaps.
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from fgcltp_jax.envs.base import ACTION_DIM
from fgcltp_jax.policy.dp import TouchProjection, check_touch
from fgcltp_jax.policy.vision import DepthEncoder

LN_EPS = 1e-5  # torch's LayerNorm default, as the original


@dataclasses.dataclass(frozen=True)
class ACTConfig:
    chunk: int = 100
    action_dim: int = ACTION_DIM
    width: int = 512
    heads: int = 8
    ff_dim: int = 3200
    encoder_layers: int = 4
    decoder_layers: int = 1
    vae_layers: int = 4
    latent_dim: int = 32
    dropout: float = 0.1
    use_touch: bool = False
    trunk_channels: tuple[int, ...] = (32, 64, 128)  # DepthEncoder's; smaller only in tests


def sine_table_1d(length: int, width: int) -> np.ndarray:
    """(length, width) fixed positions: sin on even, cos on odd channels of ``pos / 1e4^(2 (i // 2) / width)``
    (ACT's ``get_sinusoid_encoding_table``)."""
    pos = np.arange(length, dtype=np.float64)[:, None]
    angle = pos / np.power(10000.0, 2 * (np.arange(width) // 2) / width)
    table = np.where(np.arange(width) % 2 == 0, np.sin(angle), np.cos(angle))
    return table.astype(np.float32)


def sine_table_2d(height: int, width_cells: int, width: int, temperature: float = 10000.0) -> np.ndarray:
    """(height * width_cells, width) DETR ``PositionEmbeddingSine(width // 2, normalize=True)``: the
    first half encodes the row, the second the column, each coordinate scaled to (0, 2 pi]."""
    feats = width // 2
    eps, scale = 1e-6, 2 * np.pi
    y = np.arange(1, height + 1, dtype=np.float64) / (height + eps) * scale
    x = np.arange(1, width_cells + 1, dtype=np.float64) / (width_cells + eps) * scale
    dim_t = temperature ** (2 * (np.arange(feats) // 2) / feats)

    def encode(v: np.ndarray) -> np.ndarray:  # (n,) -> (n, feats), sin and cos interleaved
        p = v[:, None] / dim_t
        return np.stack([np.sin(p[:, 0::2]), np.cos(p[:, 1::2])], axis=-1).reshape(len(v), feats)

    py, px = encode(y), encode(x)
    grid = np.concatenate([np.repeat(py[:, None], width_cells, 1), np.repeat(px[None], height, 0)], axis=-1)
    return grid.reshape(height * width_cells, width).astype(np.float32)


def _attention(heads: int, dropout: float, name: str) -> nn.MultiHeadDotProductAttention:
    # broadcast_dropout=False: torch's MultiheadAttention drops each weight independently.
    return nn.MultiHeadDotProductAttention(num_heads=heads, dropout_rate=dropout, broadcast_dropout=False, name=name)


class _FeedForward(nn.Module):
    width: int
    ff_dim: int
    dropout: float

    @nn.compact
    def __call__(self, x: jax.Array, deterministic: bool) -> jax.Array:
        h = nn.Dropout(self.dropout)(nn.relu(nn.Dense(self.ff_dim, name="fc1")(x)), deterministic=deterministic)
        return nn.Dense(self.width, name="fc2")(h)


class EncoderLayer(nn.Module):
    """DETR post-norm encoder layer: ``(B, L, d)`` with positions ``(L, d)`` or ``(B, L, d)`` -> ``(B, L, d)``."""

    width: int
    heads: int
    ff_dim: int
    dropout: float

    @nn.compact
    def __call__(self, x: jax.Array, pos: jax.Array, mask: jax.Array | None = None,
                 deterministic: bool = True) -> jax.Array:
        drop = lambda y: nn.Dropout(self.dropout)(y, deterministic=deterministic)  # noqa: E731
        qk = x + pos
        a = _attention(self.heads, self.dropout, "self_attn")(qk, qk, x, mask=mask, deterministic=deterministic)
        x = nn.LayerNorm(LN_EPS, name="norm1")(x + drop(a))
        f = _FeedForward(self.width, self.ff_dim, self.dropout, name="ff")(x, deterministic)
        return nn.LayerNorm(LN_EPS, name="norm2")(x + drop(f))


class DecoderLayer(nn.Module):
    """DETR post-norm decoder layer: queries ``(B, Q, d)`` (+ ``query_pos`` (Q, d)) over memory
    ``(B, L, d)`` (+ ``pos``) -> ``(B, Q, d)``."""

    width: int
    heads: int
    ff_dim: int
    dropout: float

    @nn.compact
    def __call__(self, x: jax.Array, memory: jax.Array, query_pos: jax.Array, pos: jax.Array,
                 deterministic: bool = True) -> jax.Array:
        drop = lambda y: nn.Dropout(self.dropout)(y, deterministic=deterministic)  # noqa: E731
        attn = lambda name: _attention(self.heads, self.dropout, name)  # noqa: E731
        qk = x + query_pos
        x = nn.LayerNorm(LN_EPS, name="norm1")(x + drop(attn("self_attn")(qk, qk, x, deterministic=deterministic)))
        a = attn("cross_attn")(x + query_pos, memory + pos, memory, deterministic=deterministic)
        x = nn.LayerNorm(LN_EPS, name="norm2")(x + drop(a))
        f = _FeedForward(self.width, self.ff_dim, self.dropout, name="ff")(x, deterministic)
        return nn.LayerNorm(LN_EPS, name="norm3")(x + drop(f))


class CVAEEncoder(nn.Module):
    """``proprio (B, P), actions (B, chunk, A), is_pad (B, chunk) | None -> mu, logvar (B, latent)``."""

    config: ACTConfig

    @nn.compact
    def __call__(self, proprio: jax.Array, actions: jax.Array, is_pad: jax.Array | None = None,
                 deterministic: bool = True) -> tuple[jax.Array, jax.Array]:
        c = self.config
        lead = proprio.shape[:-1]
        cls = jnp.broadcast_to(self.param("cls", nn.initializers.normal(1.0), (c.width,)), (*lead, 1, c.width))
        tokens = jnp.concatenate([
            cls,
            nn.Dense(c.width, name="proprio_proj")(proprio)[..., None, :],
            nn.Dense(c.width, name="action_proj")(actions),
        ], axis=-2)
        pos = jnp.asarray(sine_table_1d(tokens.shape[-2], c.width))
        mask = None
        if is_pad is not None:  # padded steps are hidden as keys; CLS and proprio never are
            keep = jnp.concatenate([jnp.ones((*lead, 2), bool), ~is_pad], axis=-1)
            mask = keep[..., None, None, :]  # (B, 1 head, 1 query, L keys)
        for i in range(c.vae_layers):
            layer = EncoderLayer(c.width, c.heads, c.ff_dim, c.dropout, name=f"layer{i}")
            tokens = layer(tokens, pos, mask, deterministic)
        stats = nn.Dense(2 * c.latent_dim, name="latent_proj")(tokens[..., 0, :])
        return stats[..., : c.latent_dim], stats[..., c.latent_dim:]


class ACT(nn.Module):
    """ACT / ACT+T. Training: pass ``actions`` (and the rngs ``"latent"`` for z's reparametrisation,
    ``"dropout"`` unless deterministic); test: leave them out, z = 0, and mu, logvar are None."""

    config: ACTConfig

    @nn.compact
    def __call__(self, obs: dict, actions: jax.Array | None = None, is_pad: jax.Array | None = None,
                 deterministic: bool = True) -> tuple[jax.Array, jax.Array | None, jax.Array | None]:
        """``obs`` (module docstring), ``actions`` (B, chunk, A) or None, ``is_pad`` (B, chunk) bool or
        None -> (actions (B, chunk, A), mu (B, latent) | None, logvar (B, latent) | None)."""
        c = self.config
        check_touch(c.use_touch, obs)
        proprio = obs["proprio"]
        lead = proprio.shape[:-1]
        vae = CVAEEncoder(c, name="vae")
        mu = logvar = None
        if actions is not None:
            if actions.shape[-2:] != (c.chunk, c.action_dim):
                raise ValueError(f"expected actions (..., {c.chunk}, {c.action_dim}), got {actions.shape}")
            mu, logvar = vae(proprio, actions, is_pad, deterministic)
            z = mu + jnp.exp(0.5 * logvar) * jax.random.normal(self.make_rng("latent"), mu.shape, mu.dtype)
        else:
            if self.is_initializing():  # so that an init without actions still makes the training params
                vae(proprio, jnp.zeros((*lead, c.chunk, c.action_dim), proprio.dtype))
            z = jnp.zeros((*lead, c.latent_dim), proprio.dtype)

        extra = [nn.Dense(c.width, name="latent_out_proj")(z), nn.Dense(c.width, name="proprio_proj")(proprio)]
        if c.use_touch:
            pads = TouchProjection(c.width, name="touch")(obs["touch"])
            extra += [pads[..., 0, :], pads[..., 1, :]]
        maps = DepthEncoder(channels=c.trunk_channels, name="trunk")(obs["image"])  # (..., h, w, C)
        h, w = maps.shape[-3:-1]
        image = nn.Conv(c.width, (1, 1), name="input_proj")(maps).reshape(*lead, h * w, c.width)
        tokens = jnp.concatenate([jnp.stack(extra, axis=-2), image], axis=-2)
        extra_pos = self.param("extra_pos", nn.initializers.normal(1.0), (len(extra), c.width))
        pos = jnp.concatenate([extra_pos, jnp.asarray(sine_table_2d(h, w, c.width))], axis=0)

        for i in range(c.encoder_layers):
            layer = EncoderLayer(c.width, c.heads, c.ff_dim, c.dropout, name=f"encoder{i}")
            tokens = layer(tokens, pos, None, deterministic)
        queries = self.param("queries", nn.initializers.normal(1.0), (c.chunk, c.width))
        x = jnp.zeros((*lead, c.chunk, c.width), tokens.dtype)  # DETR: the content starts at zero
        for i in range(c.decoder_layers):
            layer = DecoderLayer(c.width, c.heads, c.ff_dim, c.dropout, name=f"decoder{i}")
            x = layer(x, tokens, queries, pos, deterministic)
        x = nn.LayerNorm(LN_EPS, name="decoder_norm")(x)
        return nn.Dense(c.action_dim, name="action_head")(x), mu, logvar


__all__ = [
    "ACTConfig",
    "sine_table_1d",
    "sine_table_2d",
    "EncoderLayer",
    "DecoderLayer",
    "CVAEEncoder",
    "ACT",
]
