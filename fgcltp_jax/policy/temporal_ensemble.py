"""ACT's temporal ensembling as a pure running sum.

ACT queries the policy at every step t for a chunk of H actions covering steps t .. t+H-1, and
executes at step t the weighted mean of every prediction made for t: those of the chunks from
steps s = max(0, t-H+1) .. t, ordered oldest first (i = 0 the oldest), with ``w_i = exp(-k i)``,
k = 0.01, normalised (the oldest prediction weighs the most). ACT keeps all chunks in a
(T, T+H, D) buffer.

Why a running sum reproduces it exactly: keep, for each of the H upcoming steps, a weighted sum of
its predictions and the sum of their weights. Each step adds exactly one prediction to every
slot (the new chunk covers all H of them), so a slot's m-th arrival is ACT's prediction i = m.
Multiplying both sums by ``e^k`` before adding the new prediction with weight 1 leaves prediction
i, after n arrivals, with weight ``e^{k(n-1-i)} = e^{k(n-1)} e^{-k i}``: ACT's weights times a
factor common to numerator and denominator, which cancels. A slot gets at most H arrivals, so the
factor stays below ``e^{k(H-1)}``. After the current step is read the slots shift by one and a
fresh, empty slot enters at the far end.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import struct

ACT_K = 0.01


@struct.dataclass
class EnsembleState:
    """``sums``: (B, H, D) weighted sum of the predictions for each of the next H steps (slot 0 =
    the current step); ``weights``: (B, H) the sum of their weights."""

    sums: jax.Array
    weights: jax.Array


def ensemble_init(batch: int, chunk: int, dim: int) -> EnsembleState:
    """The empty state (no predictions yet) for ``batch`` episodes and chunks of (chunk, dim).
    Reset one episode by selecting this state's rows where it ends."""
    return EnsembleState(jnp.zeros((batch, chunk, dim), jnp.float32), jnp.zeros((batch, chunk), jnp.float32))


def ensemble_step(state: EnsembleState, chunk: jax.Array, k: float = ACT_K) -> tuple[EnsembleState, jax.Array]:
    """Add the chunk ``(B, H, D)`` predicted at this step; return the next state and the action
    (B, D) to execute now."""
    grow = math.exp(k)
    sums = grow * state.sums + chunk
    weights = grow * state.weights + 1.0
    action = sums[:, 0] / weights[:, :1]
    shifted = EnsembleState(
        jnp.concatenate([sums[:, 1:], jnp.zeros_like(sums[:, :1])], axis=1),
        jnp.concatenate([weights[:, 1:], jnp.zeros_like(weights[:, :1])], axis=1),
    )
    return shifted, action


__all__ = ["ACT_K", "EnsembleState", "ensemble_init", "ensemble_step"]
