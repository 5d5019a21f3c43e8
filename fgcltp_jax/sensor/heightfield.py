"""Object surfaces as height fields over the gel face, and their rigid motion.

A height field is an (ny, nx) array on the profile's contact grid: the height (mm, along +z) of the
object's lowest surface above each cell at the instant of first contact, so its minimum is usually 0.
Cells with no object above them hold ``NO_SURFACE`` (``+inf`` is accepted on input and replaced).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy import ndimage

from fgcltp_jax.sensor.motion import Motion, material_points
from fgcltp_jax.sensor.profiles import SensorProfile

NO_SURFACE = 1.0e3  # mm: "nothing here"; far beyond any press depth, and finite so interpolation stays exact


def grid_points(profile: SensorProfile) -> jax.Array:
    """(ny, nx, 2) cell-centre coordinates (x, y) in mm."""
    x, y = profile.cell_centers()
    xx, yy = np.meshgrid(x, y)
    return jnp.asarray(np.stack([xx, yy], axis=-1), jnp.float32)


def to_grid_index(profile: SensorProfile, xy: jax.Array) -> jax.Array:
    """Fractional (row, col) grid indices of points ``xy`` (..., 2) mm, for map_coordinates."""
    col = (xy[..., 0] + 0.5 * profile.face[0]) / profile.cell_size - 0.5
    row = (xy[..., 1] + 0.5 * profile.face[1]) / profile.cell_size - 0.5
    return jnp.stack([row, col])


def sample(profile: SensorProfile, field: jax.Array, xy: jax.Array, *, outside: float | None = None) -> jax.Array:
    """Bilinear samples of a grid field (ny, nx) at points ``xy`` (..., 2); ``outside`` = value off the face
    (``None`` extends the edge values)."""
    index = to_grid_index(profile, xy)
    if outside is None:
        return ndimage.map_coordinates(field, list(index), order=1, mode="nearest")
    return ndimage.map_coordinates(field, list(index), order=1, mode="constant", cval=outside)


def posed(profile: SensorProfile, height: jax.Array, motion: Motion) -> jax.Array:
    """The height field after the in-plane part of ``motion`` (slide, twist), on the same grid."""
    source = material_points(motion, grid_points(profile))
    return sample(profile, height, source, outside=NO_SURFACE)


def clean(height) -> np.ndarray:
    """Host-side: float32 copy with +inf replaced by NO_SURFACE (caller has checked for NaN)."""
    h = np.asarray(height, np.float32)
    return np.where(np.isposinf(h) | (h > NO_SURFACE), NO_SURFACE, h).astype(np.float32)
