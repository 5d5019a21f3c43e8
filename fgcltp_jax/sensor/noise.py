"""The profile's own measurement noise on a clean reading (a pure function of its rng)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from fgcltp_jax.sensor.model import Reading
from fgcltp_jax.sensor.profiles import SensorProfile


def add_noise(profile: SensorProfile, reading: Reading, rng: jax.Array) -> Reading:
    """Gaussian marker, image and force/torque noise from ``profile.noise``; one frame."""
    noise = profile.noise
    k_marker, k_image, k_wrench = jax.random.split(rng, 3)
    marker_noise = jax.random.normal(k_marker, reading.markers.shape) * jnp.asarray(noise.marker_std, jnp.float32)
    wrench_std = jnp.asarray(noise.force_std + noise.torque_std, jnp.float32)
    image = reading.image + noise.image_std * jax.random.normal(k_image, reading.image.shape)
    return reading.replace(
        markers=reading.markers + marker_noise,
        marker_displacement=reading.marker_displacement + marker_noise,
        image=jnp.clip(image, 0.0, 1.0),
        wrench=reading.wrench + wrench_std * jax.random.normal(k_wrench, (6,)),
    )
