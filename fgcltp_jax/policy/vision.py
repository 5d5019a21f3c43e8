"""The depth-camera encoder every policy shares (3D-TLA and the baselines).

The 16 x 16 depth ``image`` -> conv3x3 32 s1, 64 s2, 128 s1, each GroupNorm(8) + Mish -> an
8 x 8 x 128 feature map (``__call__``). 3D-TLA reads the map as 64 tokens (``tokens``: Linear
128 -> width + a learned position, LayerNorm); Diffusion Policy puts a spatial softmax on the map, ACT
a 1x1 conv.

Parameter tree::

    conv_{0,1,2}/kernel   norm_{0,1,2}/{scale, bias}   head/{proj/{kernel, bias}, pos, ln/{scale, bias}}

(``head`` exists only where ``tokens`` was called at init.)
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

DEPTH_LEVELS = 255
"""The demos store depth as 8-bit levels; live renders are quantised the same way before encoding."""


def preprocess_depth(image: jax.Array) -> jax.Array:
    """Depth in [0, 1], (..., H, W) -> (..., H, W, 1) in [-1, 1], quantised to ``DEPTH_LEVELS``.

    Quantising here too means a policy sees the same values from a stored demo and a live render.
    """
    levels = jnp.round(jnp.clip(image, 0.0, 1.0) * DEPTH_LEVELS) / DEPTH_LEVELS
    return (2.0 * levels - 1.0)[..., None]


def mish(x: jax.Array) -> jax.Array:
    return x * jnp.tanh(jax.nn.softplus(x))


class _TokenHead(nn.Module):
    """(N, h, w, C) feature map -> (N, h * w, width) tokens: Linear, + learned position, LayerNorm."""

    width: int

    @nn.compact
    def __call__(self, fmap: jax.Array) -> jax.Array:
        n, h, w, ch = fmap.shape
        x = nn.Dense(self.width, name="proj")(fmap.reshape(n, h * w, ch))
        pos = self.param("pos", nn.initializers.normal(0.02), (h * w, self.width))
        return nn.LayerNorm(name="ln")(x + pos)


class DepthEncoder(nn.Module):
    """``__call__(image (..., 16, 16)) -> (..., 8, 8, 128)``; ``tokens(image) -> (..., 64, width)``.

    ``image`` is raw depth in [0, 1]; :func:`preprocess_depth` runs inside.
    """

    width: int = 384
    channels: tuple[int, ...] = (32, 64, 128)
    strides: tuple[int, ...] = (1, 2, 1)
    groups: int = 8

    def setup(self):
        # No conv bias: the GroupNorm right after it removes any constant per channel.
        for i, (ch, s) in enumerate(zip(self.channels, self.strides)):
            setattr(self, f"conv_{i}", nn.Conv(ch, (3, 3), strides=s, padding="SAME", use_bias=False))
            setattr(self, f"norm_{i}", nn.GroupNorm(num_groups=self.groups))
        self.head = _TokenHead(self.width)

    def _features(self, image: jax.Array) -> jax.Array:
        """(N, H, W) -> (N, H / 2, W / 2, channels[-1])."""
        x = preprocess_depth(image)
        for i in range(len(self.channels)):
            x = mish(getattr(self, f"norm_{i}")(getattr(self, f"conv_{i}")(x)))
        return x

    def __call__(self, image: jax.Array) -> jax.Array:
        # GroupNorm takes one batch axis: fold the leading axes into it.
        lead = image.shape[:-2]
        fmap = self._features(image.reshape(-1, *image.shape[-2:]))
        return fmap.reshape(*lead, *fmap.shape[1:])

    def tokens(self, image: jax.Array) -> jax.Array:
        lead = image.shape[:-2]
        tok = self.head(self._features(image.reshape(-1, *image.shape[-2:])))
        return tok.reshape(*lead, *tok.shape[1:])


__all__ = ["DEPTH_LEVELS", "preprocess_depth", "mish", "DepthEncoder"]
