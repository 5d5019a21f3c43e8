"""The tactile point-cloud tower: a PointBERT-style encoder as in ULIP-2 (paper IV-C/D, V), in Flax Linen.

Pipeline for one cloud of ``N`` points (``N`` = 529 in the paper and in ``sensor.unified``):

1. Grouping. :func:`farthest_point_sample` picks ``num_groups`` centres, :func:`knn_group` takes the
   ``group_size`` nearest points of each (xyz distances). Group xyz is made relative to its centre;
   extra channels (the displacement in mm when ``in_channels`` = 6) are kept as they are.
2. Tokenizer: PointBERT's mini-PointNet. Shared per-point MLP ``C -> 128 -> 256``, max-pool over the
   group, concat of that pooled feature with every point's 256 features, MLP ``512 -> 512 -> width``,
   max-pool again: one token per group.
3. A learned positional embedding of the centres' ABSOLUTE xyz (MLP ``3 -> 128 -> width``, GELU), a
   learnable CLS token with its own positional vector, ``depth`` pre-LN transformer blocks
   (:class:`~fgcltp_jax.models.transformer.TransformerBlock`, MLP ratio 4, GELU), final LayerNorm.
4. Output, as ULIP's PointBERT: ``concat(CLS output, max over group tokens)``, shape (B, 2 * width).

Deliberate choices:

* Absolute scale is kept: no per-sample centring or radius normalisation of the input cloud (ULIP's
  ``pc_normalize`` would erase the indentation depth the labels measure, which lives in the absolute
  z). Group shapes are translation invariant, so depth reaches the features through the centres'
  positional embedding (and, with ``in_channels`` = 6, through the displacement channels).
* Group count for 529 points. ULIP-2's 512 groups of 32 are sized for 8k-10k point clouds; on 529
  points they would cover every point ~31 times and make the sequence almost as long as the cloud.
  The base preset uses 64 groups of 32, PointBERT's own 1k-point setting (64 x 32 on 1024 points, ~2x
  coverage): here ``64 * 32 / 529`` ~ 3.9, so every point lies in ~4 groups, a group is a disc about
  6 nodes across on the 23 x 23 grid (a quarter of the pad width), and the sequence is 65 tokens.
* The tokenizer's BatchNorm is replaced by LayerNorm (over channels, per point): no ``batch_stats``
  collection to thread through training, and no coupling between the samples of a contrastive batch.
* Point order. FPS starts deterministically at index 0 (as ``pointnet2_ops``), and ties in FPS / kNN
  break by index. So: the same cloud in the same order always gives the same features; a permutation
  that keeps point 0 first gives the same features up to float rounding (tokenizer and CLS / max
  outputs are order invariant, the rest follows the point set); a permutation that moves point 0 gives
  a different centre set, and at random initialisation the features then move about as far as they do
  between two different touches -- this is NOT a small change. ``sensor.unified`` always emits the
  canonical row-major 23 x 23 order, so point 0 is the (-1, -1) node of every cloud and the pipeline is
  consistent; do not augment by shuffling the points unless point 0 is kept first.

Parameter tree (``params`` collection)::

    tokenizer/{conv1, conv2, conv3, conv4}/{kernel, bias}   tokenizer/{ln1, ln2}/{scale, bias}
    pos_embed/{fc1, fc2}/{kernel, bias}   cls_token (1, 1, width)   cls_pos (1, 1, width)
    block_{i}/...  (see ``transformer``)   final_ln/{scale, bias}
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax import lax

from fgcltp_jax.models.transformer import TransformerBlock, check_attention, check_gelu, gelu


@dataclasses.dataclass(frozen=True)
class PointEncoderConfig:
    num_groups: int = 64
    group_size: int = 32
    width: int = 384
    depth: int = 12
    heads: int = 6
    in_channels: int = 3  # 3 = xyz; 6 = xyz + displacement (mm)
    dtype: Any = jnp.float32
    gelu: str = "erf"
    """``erf`` (exact, PointBERT) or ``tanh`` (its tanh approximation)."""
    attention: str = "xla"
    """``xla``, ``cudnn`` (GPU, bfloat16) or ``auto``: :func:`~fgcltp_jax.models.transformer.attention`."""

    def __post_init__(self):
        check_gelu(self.gelu)
        check_attention(self.attention)
        if self.width % self.heads:
            raise ValueError(f"width {self.width} is not divisible by heads {self.heads}")
        if self.in_channels < 3:
            raise ValueError(f"in_channels must be >= 3 (xyz first), got {self.in_channels}")
        if min(self.num_groups, self.group_size, self.depth) < 1:
            raise ValueError("num_groups, group_size and depth must be >= 1")

    @property
    def output_dim(self) -> int:
        return 2 * self.width


POINT_PRESETS: dict[str, PointEncoderConfig] = {
    # CPU tests: 32 groups of 16 (~1x coverage of 529 points), 2 small blocks.
    "tiny": PointEncoderConfig(num_groups=32, group_size=16, width=64, depth=2, heads=2),
    # PointBERT-S width / depth / heads; 64 groups of 32 for 529 points (see module docstring).
    "base": PointEncoderConfig(num_groups=64, group_size=32, width=384, depth=12, heads=6),
}


def farthest_point_sample(points: jax.Array, k: int) -> jax.Array:
    """(k,) int32 indices of ``k`` farthest-point samples of ``points`` (N, 3); the first is index 0.

    Classic FPS: each step takes the point farthest (squared Euclidean, first index on ties) from the
    set chosen so far, with the full (N,) running minimum distance updated every step. Extra columns
    beyond xyz are ignored. Deterministic, jit- and vmap-able (``k`` static).
    """
    xyz = jnp.asarray(points)[..., :3].astype(jnp.float32)
    n = xyz.shape[0]
    if not 1 <= k <= n:
        raise ValueError(f"cannot sample {k} distinct points from {n}")

    def body(i, carry):
        idx, dist = carry
        d = jnp.sum((xyz - xyz[idx[i - 1]]) ** 2, axis=-1)
        dist = jnp.minimum(dist, d)
        return idx.at[i].set(jnp.argmax(dist).astype(jnp.int32)), dist

    idx = jnp.zeros((k,), jnp.int32)
    dist = jnp.full((n,), jnp.inf, jnp.float32)
    idx, _ = lax.fori_loop(1, k, body, (idx, dist))
    return idx


def knn_group(points: jax.Array, centers_xyz: jax.Array, k: int) -> jax.Array:
    """(G, k) int32 indices of the ``k`` nearest points (xyz distance) to each of the G centres.

    ``points`` (N, C) with xyz first, ``centers_xyz`` (G, 3). The full (G, N) distance matrix is formed
    (529 points is small) and ``lax.top_k`` picks nearest first, lower index on ties.
    """
    xyz = jnp.asarray(points)[..., :3].astype(jnp.float32)
    if not 1 <= k <= xyz.shape[0]:
        raise ValueError(f"group size {k} exceeds the {xyz.shape[0]} points")
    d = jnp.sum((jnp.asarray(centers_xyz, jnp.float32)[:, None, :] - xyz[None, :, :]) ** 2, axis=-1)
    return lax.top_k(-d, k)[1].astype(jnp.int32)


@functools.partial(jax.custom_jvp, nondiff_argnums=(1, 2))
def max_pool(x: jax.Array, axis: int, keepdims: bool = False) -> jax.Array:
    """``x.max(axis)``, with its derivative sent to one element: the first maximum, chosen by index.

    ``jnp.max``'s derivative finds the maxima by comparing the input with the output; where XLA computes
    the input twice and the two copies round differently, no element matches and the derivative is 0/0
    (seen as NaN gradients at ``--xla_backend_optimization_level=0``). Ties, measure zero in float32,
    give the whole derivative to the first maximum instead of sharing it.
    """
    return x.max(axis=axis, keepdims=keepdims)


@max_pool.defjvp
def _max_pool_jvp(axis: int, keepdims: bool, primals, tangents):
    (x,), (t,) = primals, tangents
    first = jnp.argmax(x, axis=axis, keepdims=True)
    positions = lax.broadcasted_iota(first.dtype, x.shape, axis % x.ndim)
    # A mask, not a gather: its transpose is a select, with no scatter on the way back.
    return x.max(axis=axis, keepdims=keepdims), jnp.where(positions == first, t, jnp.zeros_like(t)).sum(axis=axis, keepdims=keepdims)


def group_points(points: jax.Array, num_groups: int, group_size: int) -> tuple[jax.Array, jax.Array]:
    """One cloud (N, C) -> (neighbourhoods (G, k, C) with xyz relative to the centre, centres (G, 3))."""
    points = jnp.asarray(points)
    centers = points[farthest_point_sample(points, num_groups), :3]
    groups = points[knn_group(points, centers, group_size)]  # (G, k, C)
    return groups.at[..., :3].add(-centers[:, None, :].astype(groups.dtype)), centers


class ConcatDense(nn.Module):
    """``Dense(concat([broadcast(a), b], -1))`` without the concatenation: ``a @ W[:A] + b @ W[A:] + bias``.

    ``a`` (..., 1, A) is shared by every row of ``b`` (..., k, B). Parameters as ``nn.Dense`` on A + B
    inputs (``kernel`` (A + B, features), ``bias``), so the tree is the concatenating layer's.
    """

    features: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, a: jax.Array, b: jax.Array) -> jax.Array:
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (a.shape[-1] + b.shape[-1], self.features), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,), jnp.float32)
        kernel, bias = kernel.astype(self.dtype), bias.astype(self.dtype)
        split = a.shape[-1]
        return (a.astype(self.dtype) @ kernel[:split] + bias) + b.astype(self.dtype) @ kernel[split:]


class GroupTokenizer(nn.Module):
    """PointBERT's mini-PointNet: (..., k, C) group -> (..., width) token (LayerNorm for BatchNorm).

    ``conv3`` reads ``concat(pooled, f)`` (512 channels, the pooled half repeated over the group's k
    points). Its product is computed as ``pooled @ W[:256]`` once per group plus ``f @ W[256:]`` per
    point, the same function with neither the (..., k, 512) concatenation nor half of its product
    built: at batch 256 that tensor is 0.5 GB of bfloat16.
    """

    width: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, groups: jax.Array) -> jax.Array:
        dense = lambda n, name: nn.Dense(n, dtype=self.dtype, name=name)  # noqa: E731
        ln = lambda name: nn.LayerNorm(dtype=self.dtype, name=name)  # noqa: E731
        f = dense(256, "conv2")(nn.relu(ln("ln1")(dense(128, "conv1")(groups))))  # (..., k, 256)
        pooled = max_pool(f, -2, True)  # (..., 1, 256), global first as PointBERT
        f = ConcatDense(512, self.dtype, name="conv3")(pooled, f)
        f = dense(self.width, "conv4")(nn.relu(ln("ln2")(f)))
        return max_pool(f, -2)


class PositionalEmbedding(nn.Module):
    """Centres' absolute xyz -> (..., width): MLP 3 -> 128 -> width with GELU."""

    width: int
    dtype: Any = jnp.float32
    gelu: str = "erf"

    @nn.compact
    def __call__(self, xyz: jax.Array) -> jax.Array:
        h = gelu(nn.Dense(128, dtype=self.dtype, name="fc1")(xyz), self.gelu)
        return nn.Dense(self.width, dtype=self.dtype, name="fc2")(h)


class PointEncoder(nn.Module):
    """PointBERT-style point tower: ``__call__(points (B, N, C)) -> (B, 2 * width)``."""

    config: PointEncoderConfig = POINT_PRESETS["base"]

    @nn.compact
    def __call__(self, points: jax.Array) -> jax.Array:
        c = self.config
        points = jnp.asarray(points, jnp.float32)
        if points.ndim != 3 or points.shape[-1] != c.in_channels:
            raise ValueError(f"points must be (B, N, {c.in_channels}), got {points.shape}")
        n = points.shape[1]
        if c.num_groups > n or c.group_size > n:
            raise ValueError(f"{c.num_groups} groups of {c.group_size} need at least that many points, got {n}")
        groups, centers = jax.vmap(lambda p: group_points(p, c.num_groups, c.group_size))(points)
        tokens = GroupTokenizer(c.width, c.dtype, name="tokenizer")(groups.astype(c.dtype))  # (B, G, w)
        pos = PositionalEmbedding(c.width, c.dtype, c.gelu, name="pos_embed")(centers.astype(c.dtype))
        init = nn.initializers.normal(0.02)
        cls = self.param("cls_token", init, (1, 1, c.width), jnp.float32)
        cls_pos = self.param("cls_pos", init, (1, 1, c.width), jnp.float32)
        b = points.shape[0]
        x = jnp.concatenate([jnp.broadcast_to(cls, (b, 1, c.width)).astype(tokens.dtype), tokens], axis=1)
        x = x + jnp.concatenate([jnp.broadcast_to(cls_pos, (b, 1, c.width)).astype(pos.dtype), pos], axis=1)
        for i in range(c.depth):
            x = TransformerBlock(c.width, c.heads, dtype=c.dtype, gelu=c.gelu, attention=c.attention, name=f"block_{i}")(x)
        x = nn.LayerNorm(dtype=c.dtype, name="final_ln")(x).astype(jnp.float32)
        return jnp.concatenate([x[:, 0], max_pool(x[:, 1:], 1)], axis=-1)
