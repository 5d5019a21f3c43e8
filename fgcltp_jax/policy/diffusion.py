"""DDPM training, DDIM sampling and the weight EMA of the Diffusion Policy baseline.

As Diffusion Policy configures diffusers: T = 100 steps, ``squaredcos_cap_v2`` betas, epsilon
prediction, predicted x0 clipped to [-1, 1] (actions are min-max normalised to that range). At test
time DDIM with 10 steps (diffusers' default "leading" spacing: t = 90, 80, ..., 0), eta = 0, and
``set_alpha_to_one``: the step after t = 0 uses abar_prev = 1, so the last step returns the
(clipped) predicted x0. As diffusers' default (``use_clipped_model_output=False``) the direction
term uses the network's epsilon, not one re-derived from the clipped x0.
"""

from __future__ import annotations

import math
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

NUM_TRAIN_STEPS = 100
NUM_INFERENCE_STEPS = 10
MAX_BETA = 0.999
CLIP_SAMPLE = 1.0

EpsFn = Callable[[jax.Array, jax.Array], jax.Array]


def _alpha_bar(s: float) -> float:
    return math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2


def betas(num_steps: int = NUM_TRAIN_STEPS) -> np.ndarray:
    """``squaredcos_cap_v2`` (T,) float32: ``beta_i = min(1 - abar((i+1)/T) / abar(i/T), 0.999)``
    with ``abar(s) = cos^2((s + 0.008) / 1.008 * pi/2)`` (computed in float64, as diffusers' loop)."""
    b = [min(1 - _alpha_bar((i + 1) / num_steps) / _alpha_bar(i / num_steps), MAX_BETA) for i in range(num_steps)]
    return np.asarray(b, np.float32)


def alphas_cumprod(num_steps: int = NUM_TRAIN_STEPS) -> np.ndarray:
    """``prod_{j <= i} (1 - beta_j)`` (T,) float32 (the cumulative product in float32, as diffusers)."""
    return np.cumprod(1.0 - betas(num_steps), dtype=np.float32)


ALPHAS_CUMPROD = alphas_cumprod()


def _abar(t: jax.Array, like: jax.Array) -> jax.Array:
    a = jnp.asarray(ALPHAS_CUMPROD)[t]
    return a.reshape(a.shape + (1,) * (like.ndim - a.ndim))


def add_noise(x0: jax.Array, noise: jax.Array, t: jax.Array) -> jax.Array:
    """``sqrt(abar_t) x0 + sqrt(1 - abar_t) noise`` (diffusers ``DDPMScheduler.add_noise``).

    ``x0``, ``noise``: (B, H, D); ``t``: (B,) int in [0, T) (broadcast over trailing axes)."""
    a = _abar(t, x0)
    return jnp.sqrt(a) * x0 + jnp.sqrt(1.0 - a) * noise


def sample_timesteps(key: jax.Array, shape: tuple[int, ...]) -> jax.Array:
    """Training timesteps, uniform int32 in [0, T)."""
    return jax.random.randint(key, shape, 0, NUM_TRAIN_STEPS)


def epsilon_loss(eps_pred: jax.Array, noise: jax.Array) -> jax.Array:
    """Scalar MSE between the predicted and the true noise (DP's epsilon objective)."""
    return jnp.mean(jnp.square(eps_pred - noise))


def ddim_timesteps(num_steps: int = NUM_INFERENCE_STEPS) -> np.ndarray:
    """The DDIM schedule (num_steps,) int32, descending: ``(T // num_steps) * [n-1, ..., 0]``."""
    return (np.arange(num_steps)[::-1] * (NUM_TRAIN_STEPS // num_steps)).astype(np.int32)


def ddim_step(x: jax.Array, eps: jax.Array, t: jax.Array, num_steps: int = NUM_INFERENCE_STEPS) -> jax.Array:
    """One deterministic DDIM step (eta = 0) from timestep ``t`` (scalar int) to ``t - T // num_steps``.

    ``x``, ``eps``: (B, H, D). x0 = (x - sqrt(1 - abar_t) eps) / sqrt(abar_t), clipped to [-1, 1];
    returns ``sqrt(abar_prev) x0 + sqrt(1 - abar_prev) eps``, abar_prev = 1 past t = 0."""
    abar = jnp.asarray(ALPHAS_CUMPROD)
    prev = t - NUM_TRAIN_STEPS // num_steps
    a_t = abar[t]
    a_prev = jnp.where(prev >= 0, abar[jnp.maximum(prev, 0)], 1.0)
    x0 = jnp.clip((x - jnp.sqrt(1.0 - a_t) * eps) / jnp.sqrt(a_t), -CLIP_SAMPLE, CLIP_SAMPLE)
    return jnp.sqrt(a_prev) * x0 + jnp.sqrt(1.0 - a_prev) * eps


def ddim_sample(eps_fn: EpsFn, noise: jax.Array, num_steps: int = NUM_INFERENCE_STEPS) -> jax.Array:
    """Denoise ``noise`` (B, H, D) with ``num_steps`` DDIM steps; ``eps_fn(x (B, H, D), t (B,) int32)
    -> (B, H, D)`` is called at t = 90, 80, ..., 0 (for 10 steps)."""
    batch = noise.shape[:1]

    def step(x, t):
        return ddim_step(x, eps_fn(x, jnp.broadcast_to(t, batch)), t, num_steps), None

    x, _ = jax.lax.scan(step, noise, jnp.asarray(ddim_timesteps(num_steps)))
    return x


# EMA of the weights, as Diffusion Policy's ``EMAModel`` with its configured power 0.75,
# inv_gamma 1, update_after_step 0, min_value 0, max_value 0.9999.
EMA_POWER = 0.75
EMA_MAX_DECAY = 0.9999


def ema_decay(step: jax.Array) -> jax.Array:
    """The EMA decay of DP's ``EMAModel.get_decay(optimization_step)``.

    ``step`` is DP's ``optimization_step``: the number of EMA updates already made (0 on the first
    call of ``ema_update``, which DP makes after every optimiser step). DP computes
    ``s = max(0, step - 1)``, decay = 0 if s == 0 else ``clip(1 - (1 + s)^-0.75, 0, 0.9999)``; that
    is the issue's ``clip(1 - n^-0.75, 0, 0.9999)`` with ``n = step`` (decay 0 for n <= 1, so the
    first two updates copy the parameters)."""
    n = jnp.maximum(jnp.asarray(step, jnp.float32), 1.0)
    return jnp.clip(1.0 - n**-EMA_POWER, 0.0, EMA_MAX_DECAY)


def ema_update(ema, params, step: jax.Array):
    """``decay * ema + (1 - decay) * params`` leaf by leaf, ``decay = ema_decay(step)``.

    (DP copies, rather than averages, BatchNorm and non-trainable parameters; this tree has none.)"""
    d = ema_decay(step)
    return jax.tree_util.tree_map(lambda e, p: (d * e + (1.0 - d) * p).astype(e.dtype), ema, params)


__all__ = [
    "NUM_TRAIN_STEPS",
    "NUM_INFERENCE_STEPS",
    "ALPHAS_CUMPROD",
    "betas",
    "alphas_cumprod",
    "add_noise",
    "sample_timesteps",
    "epsilon_loss",
    "ddim_timesteps",
    "ddim_step",
    "ddim_sample",
    "ema_decay",
    "ema_update",
]
