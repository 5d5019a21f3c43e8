"""A low-resolution depth camera computed inside jit by MJX ray casting.

A pinhole camera at a fixed world pose: one ray per pixel through ``mjx.ray`` (which tests every geom
of the scene, so a geom that hides the grasp hides it from the camera too). The image is the ray
length divided by ``far``, clipped to [0, 1]; 1 where a ray hits nothing.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from fgcltp_jax.envs import mjx_compat


@dataclasses.dataclass(frozen=True)
class Camera:
    position: tuple[float, float, float] = (0.45, 0.0, 0.40)
    look_at: tuple[float, float, float] = (0.0, 0.0, 0.08)
    fovy_deg: float = 45.0
    size: tuple[int, int] = (16, 16)  # (H, W)
    far: float = 1.0  # m

    def rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Origin (3,) and unit directions (H, W, 3) in the world frame."""
        eye, target = np.asarray(self.position, np.float64), np.asarray(self.look_at, np.float64)
        forward = (target - eye) / np.linalg.norm(target - eye)
        right = np.cross(forward, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        up = np.cross(right, forward)
        h, w = self.size
        half = np.tan(np.deg2rad(self.fovy_deg) / 2)
        v = (0.5 - (np.arange(h) + 0.5) / h) * 2 * half
        u = ((np.arange(w) + 0.5) / w - 0.5) * 2 * half * w / h
        d = forward[None, None] + u[None, :, None] * right[None, None] + v[:, None, None] * up[None, None]
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        return eye.astype(np.float32), d.astype(np.float32)

    def render(self, m, d) -> jax.Array:
        """(H, W) normalised depth of the scene in ``d``."""
        origin, directions = self.rays()
        flat = jnp.asarray(directions.reshape(-1, 3))
        dist = jax.vmap(lambda v: mjx_compat.ray(m, d, jnp.asarray(origin), v))(flat)
        depth = jnp.where(dist < 0, self.far, dist) / self.far
        return jnp.clip(depth, 0.0, 1.0).reshape(self.size)
