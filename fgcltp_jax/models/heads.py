"""Small heads on top of the towers: the projection into the shared embedding space and the regression head.

* :class:`ProjectionHead` maps a tower's feature to the contrastive space (ULIP-2 uses a single
  linear map; ``hidden`` gives the Linear-GELU-Linear variant). The last layer has no bias: the
  embeddings are L2-normalised for InfoNCE, where a shared offset only wastes capacity.
* :class:`RegressionHead` predicts the physical attributes for the auxiliary regression loss (paper
  IV-D, ``L_Regre``): an MLP with GELU and a sigmoid output, since the targets are normalised to [0, 1].
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from fgcltp_jax.models.transformer import gelu


class ProjectionHead(nn.Module):
    """(..., in) -> (..., dim): Linear, or Linear-GELU-Linear when ``hidden`` is set."""

    dim: int
    hidden: int | None = None
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = jnp.asarray(x).astype(self.dtype)
        if self.hidden is not None:
            x = gelu(nn.Dense(self.hidden, dtype=self.dtype, name="fc1")(x))
        return nn.Dense(self.dim, use_bias=False, dtype=self.dtype, name="proj")(x).astype(jnp.float32)


class RegressionHead(nn.Module):
    """(..., in) -> (..., num_targets) in (0, 1): Linear-GELU-Linear-sigmoid."""

    num_targets: int
    hidden: int = 256
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = gelu(nn.Dense(self.hidden, dtype=self.dtype, name="fc1")(jnp.asarray(x).astype(self.dtype)))
        return jax.nn.sigmoid(nn.Dense(self.num_targets, dtype=self.dtype, name="fc2")(x).astype(jnp.float32))
