"""Object surfaces as height fields over the gel face, and their rigid motion.

A height field is an (ny, nx) array on the profile's contact grid: the height (mm, along +z) of the
object's lowest surface above each cell at the instant of first contact, so its minimum is usually 0.
Cells with no object above them hold ``NO_SURFACE`` (``+inf`` is accepted on input and replaced).

A height field may extend past the face by ``m`` cells on every side, shape (ny + 2m, nx + 2m): then a
slide or twist brings in object surface from beyond the face instead of empty space. The margin is
read off the shape.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy import ndimage

from fgcltp_jax.sensor.motion import Motion, material_points
from fgcltp_jax.sensor.profiles import SensorProfile

NO_SURFACE = 1.0e3  # mm: "nothing here"; far beyond any press depth, and finite so interpolation stays exact


def grid_points(profile: SensorProfile, margin: int = 0) -> jax.Array:
    """(ny + 2m, nx + 2m, 2) cell-centre coordinates (x, y) in mm of the grid with ``margin`` m."""
    x, y = profile.cell_centers()
    if margin:
        x = np.concatenate([x[0] - profile.cell_size * np.arange(margin, 0, -1), x, x[-1] + profile.cell_size * np.arange(1, margin + 1)])
        y = np.concatenate([y[0] - profile.cell_size * np.arange(margin, 0, -1), y, y[-1] + profile.cell_size * np.arange(1, margin + 1)])
    xx, yy = np.meshgrid(x, y)
    return jnp.asarray(np.stack([xx, yy], axis=-1), jnp.float32)


def margin_of(profile: SensorProfile, shape: tuple[int, ...]) -> int:
    """Cells by which a field of ``shape`` (..., rows, cols) extends past the face on each side."""
    ny, nx = profile.grid
    rows, cols = shape[-2:]
    m = (rows - ny) // 2
    if rows - ny != 2 * m or cols - nx != 2 * m or m < 0:
        raise ValueError(
            f"height field of shape {tuple(shape)} does not fit profile {profile.name!r}: expected "
            f"({ny}, {nx}) or ({ny} + 2m, {nx} + 2m) for a margin of m cells"
        )
    return m


def to_grid_index(profile: SensorProfile, xy: jax.Array, margin: int = 0) -> jax.Array:
    """Fractional (row, col) indices of points ``xy`` (..., 2) mm in a grid with ``margin``, for map_coordinates."""
    col = (xy[..., 0] + 0.5 * profile.face[0]) / profile.cell_size - 0.5 + margin
    row = (xy[..., 1] + 0.5 * profile.face[1]) / profile.cell_size - 0.5 + margin
    return jnp.stack([row, col])


def sample(profile: SensorProfile, field: jax.Array, xy: jax.Array, *, outside: float | None = None) -> jax.Array:
    """Bilinear samples of a grid field (ny + 2m, nx + 2m) at points ``xy`` (..., 2); ``outside`` = value
    off the field (``None`` extends the edge values)."""
    index = to_grid_index(profile, xy, margin_of(profile, field.shape))
    if outside is None:
        return ndimage.map_coordinates(field, list(index), order=1, mode="nearest")
    return ndimage.map_coordinates(field, list(index), order=1, mode="constant", cval=outside)


def posed(profile: SensorProfile, height: jax.Array, motion: Motion) -> jax.Array:
    """The height field after the in-plane part of ``motion`` (slide, twist), on the same grid."""
    source = material_points(motion, grid_points(profile))
    return sample(profile, height, source, outside=NO_SURFACE)


def deepest_indentation(profile: SensorProfile, height: jax.Array, motion: Motion) -> jax.Array:
    """() mm: how deep the rigid object reaches into the undeformed gel in one frame, the press depth
    minus the lowest posed surface under the face (surface from beyond the face included, which a
    slide or twist brings in). Where the object touches, the gel surface follows it, so this is the
    indentation the sensor realises. The one rule for the gel bound (``model.check_inputs``) and the
    commanded-depth bound of the touch planner. Pure; vmap it over frames."""
    return motion.depth - jnp.min(posed(profile, height, motion))


def splat(profile: SensorProfile, points: jax.Array, valid: jax.Array, margin: int = 0) -> jax.Array:
    """Height field (ny + 2m, nx + 2m) of a surface point cloud given in the sensor frame (P, 3).

    Each cell takes the mean height of its points on the side of the object that faces the gel: those
    within ``2 * cell_size`` of the cell's lowest point (a segment min picks that side; a plain min
    would bias a sloped surface towards the gel by up to half a cell's slope, a plain mean would mix
    in the far side of the object). Then the whole field is shifted so that its minimum over the face
    is 0 (first contact). A
    cell that no point hit but whose neighbours mostly were (a sampling hole inside the object, not
    its silhouette) takes the mean of its occupied neighbours. Pure; vmap it over touches.
    """
    ny, nx = profile.grid
    rows, cols = ny + 2 * margin, nx + 2 * margin
    index = to_grid_index(profile, points[..., :2], margin)
    r = jnp.floor(index[0] + 0.5).astype(jnp.int32)
    c = jnp.floor(index[1] + 0.5).astype(jnp.int32)
    inside = valid & (r >= 0) & (r < rows) & (c >= 0) & (c < cols)
    flat = jnp.where(inside, r * cols + c, rows * cols)  # out-of-grid points land in a spill cell
    z = jnp.where(inside, points[..., 2], NO_SURFACE)
    lowest_hit = jnp.full(rows * cols + 1, NO_SURFACE, points.dtype).at[flat].min(z)
    near = inside & (z <= lowest_hit[flat] + 2.0 * profile.cell_size)
    total_z = jnp.zeros(rows * cols + 1, points.dtype).at[flat].add(jnp.where(near, z, 0.0))
    hits = jnp.zeros(rows * cols + 1, points.dtype).at[flat].add(near.astype(points.dtype))
    height = jnp.where(hits > 0, total_z / jnp.maximum(hits, 1.0), NO_SURFACE)[:-1].reshape(rows, cols)
    occupied = height < NO_SURFACE
    occ = occupied.astype(points.dtype)
    window = dict(window_dimensions=(3, 3), window_strides=(1, 1), padding="SAME")
    neighbours = jax.lax.reduce_window(occ, 0.0, jax.lax.add, **window) - occ
    total = jax.lax.reduce_window(jnp.where(occupied, height, 0.0), 0.0, jax.lax.add, **window) - jnp.where(occupied, height, 0.0)
    hole = (~occupied) & (neighbours >= 5)
    height = jnp.where(hole, total / jnp.maximum(neighbours, 1.0), height)
    face = height[margin : margin + ny, margin : margin + nx]
    lowest = jnp.min(face)
    lowest = jnp.where(lowest < NO_SURFACE, lowest, 0.0)
    return jnp.where(height < NO_SURFACE, height - lowest, NO_SURFACE)


def clean(height) -> np.ndarray:
    """Host-side: float32 copy with +inf replaced by NO_SURFACE (caller has checked for NaN)."""
    h = np.asarray(height, np.float32)
    return np.where(np.isposinf(h) | (h > NO_SURFACE), NO_SURFACE, h).astype(np.float32)
