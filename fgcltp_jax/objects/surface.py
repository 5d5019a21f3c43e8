"""Dense, area-weighted samples of an object's surface near a contact, drawn on the accelerator.

Every touch of the dataset needs tens of thousands of surface points around its contact point (the
height-field splat needs a few per cell). Drawn on the host in numpy, they limited the generator on
a GPU machine (host time per touch, and the points shipped to the device). Here the faces of all
objects sit in one device-resident table (``SurfaceTable``) and ``sample`` is a pure JAX function
of (table, object id, contact, key), vmapped over the touches of a shard whatever their objects.

The rule (one place): a face is a candidate when its centroid is within ``radius`` + its longest
edge of the contact (so no face touching the ball is missed) and, for consistently wound meshes,
when its outward normal does not point away from the sensor (normal · facing > -0.3: this doubles
the useful density). Points are spread over the candidates by area with stratified draws (the
sorted quantiles ``(i + u_i) / n`` of the candidates' area: every face gets its share up to one
point, and the search runs on sorted queries), placed uniformly inside their triangle, then
displaced along the face normal by the object's texture. Every point is therefore within radius + 2
x (longest edge, at most ``library.MAX_EDGE`` for procedural meshes) + amplitude of the contact.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from fgcltp_jax.objects.textures import TextureParams, displacement, texture_params

FACING_MIN = -0.3
"""Candidate faces of a consistently wound mesh have normal · facing above this."""


@struct.dataclass
class SurfaceTable:
    """The faces of a tuple of objects, concatenated (float32) and padded so that a window of
    ``max_faces`` rows from any object's first face stays inside the arrays."""

    corner: jax.Array       # (F + max_faces, 3) first vertex of each face, mm, object frame
    edge1: jax.Array        # (F + max_faces, 3) second vertex minus the first
    edge2: jax.Array        # (F + max_faces, 3) third vertex minus the first
    normal: jax.Array       # (F + max_faces, 3) unit outward normal
    area: jax.Array         # (F + max_faces,) mm²; 0 for the padding
    start: jax.Array        # (objects,) int32 first row of each object
    count: jax.Array        # (objects,) int32 faces of each object
    cull_back: jax.Array    # (objects,) bool: winding consistent, so back faces may be culled
    texture: TextureParams  # leaves stacked over objects
    max_faces: int = struct.field(pytree_node=False)


def build_table(objects) -> SurfaceTable:
    """Host side, once per object tuple; the result can be put on the device and reused."""
    if not objects:
        raise ValueError("build_table needs at least one object")
    counts = np.array([len(o.faces) for o in objects], np.int64)
    max_faces = int(counts.max())
    tri = np.concatenate([o.vertices[o.faces] for o in objects])  # (F, 3, 3) float64
    pad = np.zeros((max_faces, 3), np.float32)

    def column(x):
        return np.concatenate([np.asarray(x, np.float32), pad[:, : x.shape[1]] if x.ndim == 2 else pad[:, 0]])

    textures = [texture_params(o.texture) for o in objects]
    return SurfaceTable(
        corner=column(tri[:, 0]),
        edge1=column(tri[:, 1] - tri[:, 0]),
        edge2=column(tri[:, 2] - tri[:, 0]),
        normal=column(np.concatenate([o.face_normals for o in objects])),
        area=column(np.concatenate([o.face_areas for o in objects])),
        start=np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int32),
        count=counts.astype(np.int32),
        cull_back=np.array([o.consistent_normals for o in objects]),
        texture=jax.tree.map(lambda *x: np.stack(x), *textures),
        max_faces=max_faces,
    )


def sample(table: SurfaceTable, obj, center, facing, radius: float, n_points: int, key):
    """``n_points`` surface samples of object ``obj`` around ``center`` (object frame, mm).

    ``facing``: unit vector from the object towards the sensor (the back-face cull's reference).
    Returns (points (n, 3), normals (n, 3), candidate_area ()): a candidate area of 0 means no face
    reached the ball and the points are meaningless (cannot happen when ``center`` lies on the
    object and ``facing`` is within 72 degrees of the normal there). Pure; vmap it over touches.
    """
    table = jax.tree.map(jnp.asarray, table)  # a host-built (numpy) table works too
    window = lambda x: jax.lax.dynamic_slice_in_dim(x, table.start[obj], table.max_faces, axis=0)
    corner, e1, e2, normal, area = map(window, (table.corner, table.edge1, table.edge2, table.normal, table.area))
    center = jnp.asarray(center, jnp.float32)
    rel = corner - center  # relative coordinates keep float32 precise far from the object origin
    to_centroid = rel + (e1 + e2) / 3.0
    longest = jnp.sqrt(jnp.maximum(jnp.maximum((e1 * e1).sum(-1), (e2 * e2).sum(-1)), ((e2 - e1) ** 2).sum(-1)))
    reach = radius + longest
    keep = ((to_centroid * to_centroid).sum(-1) <= reach * reach) & (jnp.arange(table.max_faces) < table.count[obj])
    keep &= ~table.cull_back[obj] | (normal @ jnp.asarray(facing, jnp.float32) > FACING_MIN)
    cdf = jnp.cumsum(jnp.where(keep, area, 0.0))
    total = cdf[-1]
    k_strata, k_uv = jax.random.split(key)
    quantile = (jnp.arange(n_points) + jax.random.uniform(k_strata, (n_points,))) / n_points
    # Strictly below the total, so that the search always lands on a face of positive area.
    query = jnp.minimum(quantile * total, jnp.nextafter(total, 0.0))
    pick = jnp.searchsorted(cdf, query, side="right")
    u, v = jax.random.uniform(k_uv, (2, n_points))
    flip = u + v > 1.0
    u, v = jnp.where(flip, 1.0 - u, u), jnp.where(flip, 1.0 - v, v)
    local = rel[pick] + u[:, None] * e1[pick] + v[:, None] * e2[pick]
    nrm = normal[pick]
    texture = jax.tree.map(lambda x: x[obj], table.texture)
    h = displacement(texture, local + center, nrm)
    return local + h[:, None] * nrm + center, nrm, total


def sample_surface(obj, center, radius: float, n_points: int, key, facing=None):
    """Host convenience for one ``TactileObject``: (points (n, 3), normals (n, 3)) as numpy.

    Raises ValueError naming the object when no face is within ``radius`` of ``center``."""
    table = build_table((obj,))
    if facing is None:  # no cull: every face faces
        table = table.replace(cull_back=np.zeros(1, bool))
        facing = (0.0, 0.0, 1.0)
    pts, nrm, total = _sample_jit(table, 0, np.asarray(center, np.float32), np.asarray(facing, np.float32), float(radius), int(n_points), key)
    if not float(total) > 0.0:
        raise ValueError(f"{obj.name}: no surface within {radius} mm of {np.asarray(center).tolist()}")
    return np.asarray(pts), np.asarray(nrm)


_sample_jit = jax.jit(sample, static_argnums=(4, 5))
