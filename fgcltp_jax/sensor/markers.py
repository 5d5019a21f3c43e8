"""Markers: where the printed dots of the gel are at rest and where the deformation carries them."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from fgcltp_jax.sensor import heightfield
from fgcltp_jax.sensor.profiles import SensorProfile


def rest_positions(profile: SensorProfile) -> jax.Array:
    """(N, 3) rest positions on the undeformed face (z = 0), row-major."""
    return jnp.asarray(profile.marker_rest(), jnp.float32)


def displacement_at_markers(profile: SensorProfile, surface_displacement: jax.Array) -> jax.Array:
    """(N, 3) displacement of each marker from the (ny, nx, 3) surface displacement field (sensor frame)."""
    xy = rest_positions(profile)[:, :2]
    channels = [heightfield.sample(profile, surface_displacement[..., c], xy) for c in range(3)]
    return jnp.stack(channels, axis=-1)
