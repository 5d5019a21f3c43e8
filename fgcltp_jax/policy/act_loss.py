"""The two terms of ACT's CVAE objective: the L1 reconstruction of the action chunk and the KL of
the style posterior to N(0, I). ACT trains on ``l1 + kl_weight * kl``."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def kl_divergence(mu: jax.Array, logvar: jax.Array) -> jax.Array:
    """Scalar ``KL(N(mu, exp(logvar)) || N(0, I))``, summed over latent dims, mean over the batch
    (ACT's ``total_kld``): ``mean_b sum_j -(1 + logvar - mu^2 - exp(logvar)) / 2``; inputs (B, Z)."""
    kld = -0.5 * (1.0 + logvar - jnp.square(mu) - jnp.exp(logvar))
    return jnp.mean(jnp.sum(kld, axis=-1))


def l1_chunk_loss(pred: jax.Array, target: jax.Array, is_pad: jax.Array) -> jax.Array:
    """Scalar mean ``|pred - target|`` over the elements of non-padded steps.

    ``pred``, ``target``: (B, H, D); ``is_pad``: (B, H) bool, True past an episode's end (those
    targets are repeats or zeros, never supervision). Divides by the count of non-padded elements,
    so the scale does not depend on how much of the batch is padding (ACT's original divides by
    all B*H*D elements instead)."""
    keep = jnp.broadcast_to(~is_pad[..., None], pred.shape)
    # where, not a 0/1 product, so that a non-finite padded target cannot leak into the sum.
    total = jnp.sum(jnp.where(keep, jnp.abs(pred - target), 0.0))
    return total / jnp.maximum(jnp.sum(keep), 1)


__all__ = ["kl_divergence", "l1_chunk_loss"]
