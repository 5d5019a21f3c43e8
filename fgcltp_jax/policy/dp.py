"""Diffusion Policy (Chi et al. 2023), CNN variant in its real-robot configuration, on this project's
observations; DP+T adds the frozen FG-CLTP touch features.

Per observation frame (t-1, t): the shared depth trunk (``vision.DepthEncoder``) -> ``SpatialSoftmax``
(32 keypoints) -> Linear 64, then proprio and, for DP+T, each pad's touch feature through LN + Linear
64. The frames' features are concatenated into one global condition of a ``ConditionalUnet1D``
(diffusion_policy's ``conditional_unet1d.py``) that predicts the noise epsilon of a (16, 10) chunk.

The UNet follows the original's indexing exactly. The down path keeps a skip after each level and
halves the length except at the last (16 -> 8 -> 4). The up path has one level fewer than the down
path and upsamples at each of its levels (the original's ``is_last`` test never fires there), so the
first level's skip is never used and the output is back at 16. Horizons must be divisible by
``2 ** (len(down_dims) - 1)``.

An observation is a dict as 3D-TLA's (``tla.py``), each entry with the frames axis To after the batch::

    image   (B, To, 16, 16)  depth in [0, 1]
    proprio (B, To, P)       normalised
    touch   (B, To, 2, F)    FG-CLTP pooled feature per pad (read only with ``use_touch``)

Any leading batch shape works in place of B, so the model vmaps: the UNet's group norms reduce over
each sample's own axes, and the trunk folds frames into one batch axis.
"""

from __future__ import annotations

import dataclasses
import math

import flax.linen as nn
import jax
import jax.numpy as jnp

from fgcltp_jax.envs.base import ACTION_DIM
from fgcltp_jax.policy.vision import DepthEncoder


@dataclasses.dataclass(frozen=True)
class DPConfig:
    obs_horizon: int = 2  # frames t-1, t
    horizon: int = 16  # predicted actions
    action_dim: int = ACTION_DIM
    keypoints: int = 32
    image_features: int = 64  # the Linear after the spatial softmax
    touch_features: int = 64  # per pad, DP+T only
    use_touch: bool = False
    down_dims: tuple[int, ...] = (256, 512, 1024)
    kernel_size: int = 5
    groups: int = 8
    step_embed_dim: int = 128  # sinusoidal width; its MLP is 4x wider
    trunk_channels: tuple[int, ...] = (32, 64, 128)  # DepthEncoder's; smaller only in tests


class SpatialSoftmax(nn.Module):
    """``(B, H, W, C) -> (B, 2 K)``: a 1x1 conv to K maps, a softmax over space per map, and each
    map's expected (x, y) on a [-1, 1] grid (robomimic's ``SpatialSoftmax``, temperature 1)."""

    keypoints: int = 32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        h, w = x.shape[-3:-1]
        logits = nn.Conv(self.keypoints, (1, 1), name="keypoints")(x)
        attn = jax.nn.softmax(logits.reshape(*x.shape[:-3], h * w, self.keypoints).astype(jnp.float32), axis=-2)
        ys, xs = jnp.meshgrid(jnp.linspace(-1.0, 1.0, h), jnp.linspace(-1.0, 1.0, w), indexing="ij")
        grid = jnp.stack([xs.ravel(), ys.ravel()], axis=-1)  # (HW, 2) as (x, y)
        points = jnp.einsum("...pk,pc->...kc", attn, grid)
        return points.reshape(*x.shape[:-3], 2 * self.keypoints)


class TouchProjection(nn.Module):
    """``(B, 2, F) -> (B, 2, features)``: LayerNorm + Linear, shared by the two pads (the frozen
    features come from one encoder, so one projection fits both)."""

    features: int

    @nn.compact
    def __call__(self, touch: jax.Array) -> jax.Array:
        return nn.Dense(self.features, name="proj")(nn.LayerNorm(epsilon=1e-5, name="ln")(touch))


def check_touch(use_touch: bool, obs: dict) -> None:
    """A clear error for a touch model called without its touch features."""
    if use_touch and obs.get("touch") is None:
        raise ValueError("use_touch=True needs obs['touch'], the touch features (..., 2, F)")


class DPObsEncoder(nn.Module):
    """Observations -> the global condition ``(B, obs_horizon * (image_features + P [+ 2 touch_features]))``."""

    config: DPConfig

    @nn.compact
    def __call__(self, obs: dict) -> jax.Array:
        """``obs``: image (B, To, H, W), proprio (B, To, P), touch (B, To, 2, F) with ``use_touch``."""
        c = self.config
        check_touch(c.use_touch, obs)
        proprio = obs["proprio"]
        if proprio.shape[-2] != c.obs_horizon:
            raise ValueError(f"expected {c.obs_horizon} observation frames, got proprio {proprio.shape}")
        lead = proprio.shape[:-1]  # (..., To)
        maps = DepthEncoder(channels=c.trunk_channels, name="trunk")(obs["image"])  # (..., To, h, w, C): one trunk
        points = SpatialSoftmax(c.keypoints, name="spatial_softmax")(maps)
        parts = [nn.Dense(c.image_features, name="image_proj")(points), proprio]
        if c.use_touch:
            pads = TouchProjection(c.touch_features, name="touch")(obs["touch"])
            parts.append(pads.reshape(*lead, 2 * c.touch_features))
        per_frame = jnp.concatenate(parts, axis=-1)
        return per_frame.reshape(*lead[:-1], -1)  # frames concatenated, oldest first


def sinusoidal_embedding(t: jax.Array, dim: int) -> jax.Array:
    """``(B,) -> (B, dim)``: [sin, cos] of t times ``exp(-ln(1e4) i / (dim/2 - 1))`` (DP's ``SinusoidalPosEmb``)."""
    half = dim // 2
    freqs = jnp.exp(-math.log(10000.0) * jnp.arange(half) / (half - 1))
    args = jnp.asarray(t, jnp.float32)[..., None] * freqs
    return jnp.concatenate([jnp.sin(args), jnp.cos(args)], axis=-1)


class Conv1dBlock(nn.Module):
    """``(B, T, C) -> (B, T, features)``: Conv1d (same length) + GroupNorm + Mish."""

    features: int
    kernel_size: int
    groups: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = nn.Conv(self.features, (self.kernel_size,), padding=self.kernel_size // 2, name="conv")(x)
        # Explicit axes: statistics per sample over (T, C), whatever the leading (vmapped) shape.
        x = nn.GroupNorm(num_groups=self.groups, epsilon=1e-5, reduction_axes=(-2, -1), name="norm")(x)
        return jax.nn.mish(x)


class ConditionalResidualBlock1D(nn.Module):
    """``(B, T, C), (B, D) -> (B, T, features)``: two Conv1dBlocks, FiLM (per-channel scale and bias
    from Mish -> Linear of the condition) after the first, and a 1x1 conv residual when C changes."""

    features: int
    kernel_size: int
    groups: int

    @nn.compact
    def __call__(self, x: jax.Array, cond: jax.Array) -> jax.Array:
        h = Conv1dBlock(self.features, self.kernel_size, self.groups, name="block0")(x)
        film = nn.Dense(2 * self.features, name="film")(jax.nn.mish(cond))
        scale, bias = jnp.split(film[..., None, :], 2, axis=-1)
        h = Conv1dBlock(self.features, self.kernel_size, self.groups, name="block1")(scale * h + bias)
        residual = x if x.shape[-1] == self.features else nn.Conv(self.features, (1,), name="residual")(x)
        return h + residual


class ConditionalUnet1D(nn.Module):
    """``(B, T, A), (B,), (B, D) -> (B, T, A)``: epsilon of a noisy chunk, given the diffusion step and
    the global condition."""

    action_dim: int
    down_dims: tuple[int, ...] = (256, 512, 1024)
    kernel_size: int = 5
    groups: int = 8
    step_embed_dim: int = 128

    @nn.compact
    def __call__(self, sample: jax.Array, timestep: jax.Array, global_cond: jax.Array) -> jax.Array:
        levels = len(self.down_dims)
        if sample.shape[-2] % 2 ** (levels - 1):
            raise ValueError(f"horizon {sample.shape[-2]} is not divisible by 2 ** {levels - 1}")
        block = lambda f, name: ConditionalResidualBlock1D(f, self.kernel_size, self.groups, name=name)  # noqa: E731
        t = jnp.broadcast_to(timestep, sample.shape[:-2])
        step = sinusoidal_embedding(t, self.step_embed_dim)
        step = jax.nn.mish(nn.Dense(4 * self.step_embed_dim, name="step_fc1")(step))
        step = nn.Dense(self.step_embed_dim, name="step_fc2")(step)
        cond = jnp.concatenate([step, global_cond], axis=-1)

        x, skips = sample, []
        for i, f in enumerate(self.down_dims):
            x = block(f, f"down{i}_0")(x, cond)
            x = block(f, f"down{i}_1")(x, cond)
            skips.append(x)
            if i < levels - 1:
                x = nn.Conv(f, (3,), strides=2, padding=1, name=f"down{i}_downsample")(x)
        for i in range(2):
            x = block(self.down_dims[-1], f"mid{i}")(x, cond)
        for i, f in enumerate(reversed(self.down_dims[:-1])):
            x = jnp.concatenate([x, skips.pop()], axis=-1)
            x = block(f, f"up{i}_0")(x, cond)
            x = block(f, f"up{i}_1")(x, cond)
            # torch ConvTranspose1d(k4, s2, p1) doubles the length; lax pads the dilated input by k-1-p.
            x = nn.ConvTranspose(f, (4,), strides=(2,), padding=((2, 2),), name=f"up{i}_upsample")(x)
        x = Conv1dBlock(self.down_dims[0], self.kernel_size, self.groups, name="final_block")(x)
        return nn.Conv(self.action_dim, (1,), name="final_conv")(x)


class DiffusionPolicy(nn.Module):
    """DP / DP+T's epsilon network. ``encode`` once per observation, then ``denoise`` at each sampler
    step (``diffusion.ddim_sample(lambda x, t: denoise(x, t, cond), noise)``); ``__call__`` does both
    (training, and ``init``)."""

    config: DPConfig

    def setup(self) -> None:
        c = self.config
        self.obs_encoder = DPObsEncoder(c)
        self.unet = ConditionalUnet1D(c.action_dim, c.down_dims, c.kernel_size, c.groups, c.step_embed_dim)

    def encode(self, obs: dict) -> jax.Array:
        """Observations (module docstring) -> the condition (B, D)."""
        return self.obs_encoder(obs)

    def denoise(self, noisy: jax.Array, timestep: jax.Array, cond: jax.Array) -> jax.Array:
        """``noisy`` (B, horizon, A), ``timestep`` (B,) or scalar int, ``cond`` (B, D) -> epsilon (B, horizon, A)."""
        c = self.config
        if noisy.shape[-2:] != (c.horizon, c.action_dim):
            raise ValueError(f"expected noisy actions (..., {c.horizon}, {c.action_dim}), got {noisy.shape}")
        return self.unet(noisy, timestep, cond)

    def __call__(self, obs: dict, noisy: jax.Array, timestep: jax.Array) -> jax.Array:
        """Epsilon (B, horizon, A) of ``noisy`` (B, horizon, A) at ``timestep`` (B,), given ``obs``."""
        return self.denoise(noisy, timestep, self.encode(obs))


__all__ = [
    "DPConfig",
    "SpatialSoftmax",
    "TouchProjection",
    "DPObsEncoder",
    "sinusoidal_embedding",
    "Conv1dBlock",
    "ConditionalResidualBlock1D",
    "ConditionalUnet1D",
    "DiffusionPolicy",
]
