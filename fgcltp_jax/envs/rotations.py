"""Rotation conventions of the scenes: rotation matrices, MuJoCo quaternions and the 6D form of actions.

The 6D rotation (Zhou et al., CVPR 2019) is the first two *columns* of the rotation matrix,
concatenated: ``r6 = [R[:, 0], R[:, 1]]``. It maps back by Gram-Schmidt: normalise the first column,
remove its part from the second and normalise, and take their cross product as the third column. Any
6-vector whose two halves are not parallel maps to a rotation, so a policy may output raw numbers;
``sixd_valid`` says which do not (a zero half, parallel halves), and the scenes treat those as invalid.
Quaternions are MuJoCo's ``(w, x, y, z)``.
"""

from __future__ import annotations

import jax.numpy as jnp

_EPS = 1e-8
# Below this sine between the two halves their cross direction is float32 rounding, not a choice.
_MIN_SINE = 1e-4


def matrix_to_6d(rotation: jnp.ndarray) -> jnp.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 6): first column, then second column."""
    return jnp.concatenate([rotation[..., :, 0], rotation[..., :, 1]], axis=-1)


def sixd_to_matrix(r6: jnp.ndarray) -> jnp.ndarray:
    """(..., 6) -> (..., 3, 3) by Gram-Schmidt on the two columns (see the module docstring)."""
    a, b = r6[..., :3], r6[..., 3:]
    c1 = a / jnp.maximum(jnp.linalg.norm(a, axis=-1, keepdims=True), _EPS)
    b = b - jnp.sum(c1 * b, axis=-1, keepdims=True) * c1
    c2 = b / jnp.maximum(jnp.linalg.norm(b, axis=-1, keepdims=True), _EPS)
    c3 = jnp.cross(c1, c2)
    return jnp.stack([c1, c2, c3], axis=-1)


def sixd_valid(r6: jnp.ndarray) -> jnp.ndarray:
    """(..., 6) -> (...) bool: finite, with a non-zero first half and a second half not parallel to
    it, so that ``sixd_to_matrix`` gives the rotation asked for (not an arbitrary one, or a non-rotation)."""
    a, b = r6[..., :3], r6[..., 3:]
    na, nb = jnp.linalg.norm(a, axis=-1), jnp.linalg.norm(b, axis=-1)
    sine = jnp.linalg.norm(jnp.cross(a, b), axis=-1) / jnp.maximum(na * nb, _EPS * _EPS)
    return jnp.isfinite(r6).all(axis=-1) & (na > _EPS) & (nb > _EPS) & (sine > _MIN_SINE)


def quat_to_matrix(q: jnp.ndarray) -> jnp.ndarray:
    """(..., 4) unit quaternions (w, x, y, z) -> (..., 3, 3)."""
    q = q / jnp.maximum(jnp.linalg.norm(q, axis=-1, keepdims=True), _EPS)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def matrix_to_quat(rotation: jnp.ndarray) -> jnp.ndarray:
    """(..., 3, 3) -> (..., 4) with w >= 0 (Shepperd's method: the largest of four candidates)."""
    m = rotation
    t = jnp.stack(
        [
            1 + m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2],
            1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
            1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2],
            1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2],
        ],
        axis=-1,
    )
    candidates = jnp.stack(
        [
            jnp.stack([t[..., 0], m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1),
            jnp.stack([m[..., 2, 1] - m[..., 1, 2], t[..., 1], m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0]], -1),
            jnp.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0], t[..., 2], m[..., 1, 2] + m[..., 2, 1]], -1),
            jnp.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1], t[..., 3]], -1),
        ],
        axis=-2,
    )
    best = jnp.argmax(t, axis=-1)
    q = jnp.take_along_axis(candidates, best[..., None, None], axis=-2)[..., 0, :]
    q = q / jnp.maximum(jnp.linalg.norm(q, axis=-1, keepdims=True), _EPS)
    return jnp.where(q[..., :1] < 0, -q, q)


def axis_angle(axis, angle) -> jnp.ndarray:
    """(3, 3) rotation by ``angle`` radians about the unit vector ``axis`` (Rodrigues)."""
    axis = jnp.asarray(axis, jnp.float32)
    axis = axis / jnp.linalg.norm(axis)
    k = jnp.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return jnp.eye(3) + jnp.sin(angle) * k + (1.0 - jnp.cos(angle)) * (k @ k)
