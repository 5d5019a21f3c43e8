"""The tactile-image tower: a small ViT trained from scratch, in Flax Linen.

No pretrained image weights are available offline (ULIP-2 uses a frozen CLIP/SLIP vision tower; none is
shipped with this project and nothing is downloaded at run time), so this ViT starts from random
initialisation. The parameter names follow the ViT layout closely enough that a converter from timm /
open_clip weights can be added later.

Architecture (ViT, as timm ``VisionTransformer`` with a CLS token): fixed normalisation
``(x - 0.5) / 0.5`` of images in [0, 1], patch embedding (a conv with kernel = stride = ``patch``),
a learnable CLS token, learned positional embedding over ``1 + (H / patch) * (W / patch)`` tokens,
``depth`` pre-LN :class:`~fgcltp_jax.models.transformer.TransformerBlock` s (MLP ratio 4, GELU), final
LayerNorm, output the CLS feature (B, width).

The positional table is sized for ``config.image_size``, so inputs must have exactly that (H, W); both
must be multiples of ``patch`` (a ``ValueError`` otherwise). The sensor profiles render 128 x 128,
96 x 96 and 120 x 160 images: resize or crop to the preset's size upstream (120 is no multiple of 16).

Parameter tree (``params`` collection)::

    patch_embed/{kernel (p, p, 3, width), bias}   cls_token (1, 1, width)   pos_embed (1, 1 + L, width)
    block_{i}/...  (see ``transformer``)   final_ln/{scale, bias}
"""

from __future__ import annotations

import dataclasses
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from fgcltp_jax.models.transformer import TransformerBlock, check_attention, check_gelu

IMAGE_MEAN = 0.5
IMAGE_STD = 0.5


@dataclasses.dataclass(frozen=True)
class ImageEncoderConfig:
    image_size: tuple[int, int] = (128, 128)  # (H, W)
    patch: int = 16
    width: int = 384
    depth: int = 12
    heads: int = 6
    dtype: Any = jnp.float32
    gelu: str = "erf"
    """``erf`` (exact, ViT) or ``tanh`` (its tanh approximation)."""
    attention: str = "xla"
    """``xla``, ``cudnn`` (GPU, bfloat16) or ``auto``: :func:`~fgcltp_jax.models.transformer.attention`."""

    def __post_init__(self):
        check_gelu(self.gelu)
        check_attention(self.attention)
        h, w = self.image_size
        if h % self.patch or w % self.patch:
            raise ValueError(f"image_size {self.image_size} is not divisible by patch {self.patch}")
        if self.width % self.heads:
            raise ValueError(f"width {self.width} is not divisible by heads {self.heads}")

    @property
    def grid(self) -> tuple[int, int]:
        return self.image_size[0] // self.patch, self.image_size[1] // self.patch

    @property
    def num_patches(self) -> int:
        return self.grid[0] * self.grid[1]


IMAGE_PRESETS: dict[str, ImageEncoderConfig] = {
    # CPU tests: 32 x 32 images -> 2 x 2 patches.
    "tiny": ImageEncoderConfig(image_size=(32, 32), patch=16, width=64, depth=2, heads=2),
    # ViT-S/16-like on the gelstereo2 / Contact3D-Sim 128 x 128 render: 8 x 8 patches.
    "base": ImageEncoderConfig(image_size=(128, 128), patch=16, width=384, depth=12, heads=6),
}


class ImageEncoder(nn.Module):
    """ViT tower: ``__call__(images (B, H, W, 3) in [0, 1]) -> (B, width)`` CLS feature."""

    config: ImageEncoderConfig = IMAGE_PRESETS["base"]

    @nn.compact
    def __call__(self, images: jax.Array) -> jax.Array:
        c = self.config
        images = jnp.asarray(images, jnp.float32)
        if images.ndim != 4 or images.shape[-1] != 3:
            raise ValueError(f"images must be (B, H, W, 3), got {images.shape}")
        h, w = images.shape[1:3]
        if h % c.patch or w % c.patch:
            raise ValueError(f"image size {(h, w)} is not divisible by patch {c.patch}")
        if (h, w) != tuple(c.image_size):
            raise ValueError(f"image size {(h, w)} differs from the configured {tuple(c.image_size)}")
        x = ((images - IMAGE_MEAN) / IMAGE_STD).astype(c.dtype)
        patch = (c.patch, c.patch)
        x = nn.Conv(c.width, patch, strides=patch, padding="VALID", dtype=c.dtype, name="patch_embed")(x)
        b = x.shape[0]
        x = x.reshape(b, -1, c.width)  # (B, L, width), row-major over the patch grid
        init = nn.initializers.normal(0.02)
        cls = self.param("cls_token", init, (1, 1, c.width), jnp.float32)
        pos = self.param("pos_embed", init, (1, 1 + c.num_patches, c.width), jnp.float32)
        x = jnp.concatenate([jnp.broadcast_to(cls, (b, 1, c.width)).astype(x.dtype), x], axis=1) + pos.astype(x.dtype)
        for i in range(c.depth):
            x = TransformerBlock(c.width, c.heads, dtype=c.dtype, gelu=c.gelu, attention=c.attention, name=f"block_{i}")(x)
        return nn.LayerNorm(dtype=c.dtype, name="final_ln")(x[:, 0]).astype(jnp.float32)
