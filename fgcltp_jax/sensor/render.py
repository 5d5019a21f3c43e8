"""The rendered tactile image: a top-down view of the shaded, deformed gel with its dark marker dots.

Shading is Lambertian under the profile's coloured directional lights, with the surface slopes scaled
by ``relief_gain`` (the reflective coating and camera optics of a GelSight-style sensor turn small slopes
into strong colour changes). Markers are drawn by mapping each pixel back to the gel's rest
configuration (``X = x - u(x)``, first order in the displacement) and testing the distance to the
nearest node of the rest marker lattice: O(pixels), independent of the marker count.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from fgcltp_jax.sensor import heightfield
from fgcltp_jax.sensor.profiles import SensorProfile


def pixel_points(profile: SensorProfile) -> jax.Array:
    """(H, W, 2) pixel-centre coordinates in mm; the image spans the whole face, +y up."""
    height, width = profile.image_size
    fx, fy = profile.face
    x = (np.arange(width) + 0.5) * fx / width - 0.5 * fx
    y = 0.5 * fy - (np.arange(height) + 0.5) * fy / height
    xx, yy = np.meshgrid(x, y)
    return jnp.asarray(np.stack([xx, yy], axis=-1), jnp.float32)


def render(profile: SensorProfile, surface_displacement: jax.Array) -> jax.Array:
    """(H, W, 3) image in [0, 1] from the (ny, nx, 3) surface displacement (sensor frame, mm)."""
    light = profile.lighting
    pix = pixel_points(profile)
    height, width = profile.image_size
    px = profile.face[0] / width
    py = profile.face[1] / height
    z = heightfield.sample(profile, surface_displacement[..., 2], pix)
    # Image rows run towards -y.
    dz_dy = -jnp.gradient(z, axis=0) / py
    dz_dx = jnp.gradient(z, axis=1) / px
    normal = jnp.stack([-light.relief_gain * dz_dx, -light.relief_gain * dz_dy, jnp.ones_like(z)], axis=-1)
    normal = normal / jnp.linalg.norm(normal, axis=-1, keepdims=True)
    directions = jnp.asarray(light.directions, jnp.float32)
    directions = directions / jnp.linalg.norm(directions, axis=-1, keepdims=True)
    lambert = jnp.maximum(normal @ directions.T, 0.0)  # (H, W, L)
    shade = jnp.asarray(light.ambient, jnp.float32) + lambert @ jnp.asarray(light.colors, jnp.float32)

    u_xy = jnp.stack([heightfield.sample(profile, surface_displacement[..., c], pix) for c in range(2)], axis=-1)
    rest = pix - u_xy
    rows, cols = profile.marker_grid
    origin = -0.5 * (jnp.asarray([cols, rows], jnp.float32) - 1.0) * profile.marker_pitch
    lattice = jnp.clip(jnp.round((rest - origin) / profile.marker_pitch), 0.0, jnp.asarray([cols - 1, rows - 1], jnp.float32))
    distance = jnp.linalg.norm(rest - (origin + lattice * profile.marker_pitch), axis=-1)
    soft = 0.5 * max(px, py)
    coverage = jnp.clip((light.marker_radius - distance) / soft + 0.5, 0.0, 1.0)[..., None]
    image = shade * (1.0 - coverage) + jnp.asarray(light.marker_color, jnp.float32) * coverage
    return jnp.clip(image, 0.0, 1.0)
