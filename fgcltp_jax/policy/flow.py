"""Flow matching for the 3D-TLA action head, as openpi's pi0.

Convention (openpi): t = 1 is noise, t = 0 is data. A chunk of actions ``a`` (B, H, D) and noise
``e`` of the same shape give the straight path ``x_t = t e + (1 - t) a``, whose velocity
``dx_t/dt = e - a`` is the regression target. Sampling integrates from t = 1 to t = 0 with Euler
steps of ``dt = -1/steps``.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

# Beta(1.5, 1) puts more mass near t = 1 (noisy inputs); the affine map keeps t away from 0.
TIME_ALPHA = 1.5
TIME_MIN = 1e-3

VelocityFn = Callable[[jax.Array, jax.Array], jax.Array]


def sample_time(key: jax.Array, shape: tuple[int, ...]) -> jax.Array:
    """Flow times ``Beta(1.5, 1) * 0.999 + 0.001`` of ``shape``, in [1e-3, 1].

    Beta(a, 1) has CDF x^a, so it is drawn exactly as U^(1/a): the same law as
    ``jax.random.beta(key, 1.5, 1)`` without its rejection loop (slow to compile)."""
    u = jax.random.uniform(key, shape)
    return u ** (1.0 / TIME_ALPHA) * (1.0 - TIME_MIN) + TIME_MIN


def _expand(t: jax.Array, like: jax.Array) -> jax.Array:
    t = jnp.asarray(t)
    return t.reshape(t.shape + (1,) * (like.ndim - t.ndim))


def interpolate(noise: jax.Array, actions: jax.Array, t: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(x_t, u)``: ``x_t = t e + (1 - t) a`` and the target velocity ``u = e - a``.

    ``noise``, ``actions``: (B, H, D); ``t``: (B,) (any leading shape of ``actions``, broadcast
    over the trailing axes)."""
    t = _expand(t, actions)
    return t * noise + (1.0 - t) * actions, noise - actions


def flow_loss(v: jax.Array, noise: jax.Array, actions: jax.Array) -> jax.Array:
    """Scalar ``mean((v - (e - a))^2)`` over batch, horizon and action dims; ``v``: (B, H, D)."""
    return jnp.mean(jnp.square(v - (noise - actions)))


def euler_sample(velocity_fn: VelocityFn, noise: jax.Array, steps: int = 10) -> jax.Array:
    """Integrate ``dx/dt = velocity_fn(x, t)`` from ``x = noise`` at t = 1 to t = 0.

    ``velocity_fn(x (B, H, D), t (B,)) -> (B, H, D)`` is evaluated at t = 1, 1 - 1/steps, ...,
    1/steps (t broadcast over the batch, as openpi passes it). The times are a fixed table, not
    an accumulated ``t += dt``, so they carry no float drift and the last step lands on t = 0."""
    dt = -1.0 / steps
    batch = noise.shape[:1]

    # Computed in float64 on the host: XLA may turn an in-graph i / steps into i * (1 / steps).
    times = jnp.asarray(np.arange(steps, 0, -1) / steps, jnp.float32)

    def step(x, t):
        return x + dt * velocity_fn(x, jnp.broadcast_to(t, batch)), None

    x, _ = jax.lax.scan(step, noise, times)
    return x


def posemb_sincos(t: jax.Array, width: int, min_period: float = 4e-3, max_period: float = 4.0) -> jax.Array:
    """Sine-cosine embedding of scalar positions ``t`` (B,) -> (B, width), as openpi: periods
    geometric from ``min_period`` to ``max_period``, sines then cosines. The small ``min_period``
    resolves the fine differences of t in [0, 1]."""
    if width % 2:
        raise ValueError(f"width must be even, got {width}")
    fraction = jnp.linspace(0.0, 1.0, width // 2)
    period = min_period * (max_period / min_period) ** fraction
    angle = jnp.einsum("i,j->ij", t, 2 * jnp.pi / period, precision=jax.lax.Precision.HIGHEST)
    return jnp.concatenate([jnp.sin(angle), jnp.cos(angle)], axis=-1)


__all__ = ["sample_time", "interpolate", "flow_loss", "euler_sample", "posemb_sincos"]
