"""Analytic indenters as height fields on a profile's contact grid (see ``sensor.heightfield``).

Each returns an (ny, nx) float32 array whose minimum is 0 (first contact) and ``NO_SURFACE`` where the
object is absent. Positions are in mm in the sensor frame; angles in radians about +z.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from fgcltp_jax.sensor.heightfield import NO_SURFACE, grid_points
from fgcltp_jax.sensor.profiles import SensorProfile


def _grid(profile: SensorProfile, center):
    x, y = profile.cell_centers()
    xx, yy = np.meshgrid(x, y)
    return xx - center[0], yy - center[1]


def _positive(**sizes) -> None:
    """Sizes must be > 0 mm: a negative radius would put the surface inside the gel, not on it."""
    for name, value in sizes.items():
        if not value > 0:  # also refuses NaN
            raise ValueError(f"{name} must be > 0 mm, got {value}")


def _along_across(dx, dy, angle):
    c, s = np.cos(angle), np.sin(angle)
    return c * dx + s * dy, -s * dx + c * dy


def sphere(profile: SensorProfile, radius: float, center=(0.0, 0.0)) -> np.ndarray:
    """The cap of a sphere whose lowest point touches the face at ``center``."""
    _positive(radius=radius)
    dx, dy = _grid(profile, center)
    r2 = dx * dx + dy * dy
    inside = r2 < radius * radius
    return np.where(inside, radius - np.sqrt(np.maximum(radius * radius - r2, 0.0)), NO_SURFACE).astype(np.float32)


def cylinder(profile: SensorProfile, radius: float, angle: float = 0.0, center=(0.0, 0.0), length: float = np.inf) -> np.ndarray:
    """A cylinder lying on the face, its axis through ``center`` at ``angle`` from +x, of finite ``length``."""
    _positive(radius=radius, length=length)
    along, across = _along_across(*_grid(profile, center), angle)
    inside = (np.abs(across) < radius) & (np.abs(along) <= 0.5 * length)
    h = radius - np.sqrt(np.maximum(radius * radius - across * across, 0.0))
    return np.where(inside, h, NO_SURFACE).astype(np.float32)


def capsule(profile: SensorProfile, radius: float, length: float, angle: float = 0.0, center=(0.0, 0.0)) -> np.ndarray:
    """A capsule (a cylinder of ``length`` with hemispherical ends) lying on the face at ``angle``."""
    _positive(radius=radius)
    if not length >= 0:  # length 0 is a sphere
        raise ValueError(f"length must be >= 0 mm, got {length}")
    return np.asarray(capsule_over(grid_points(profile), radius, length, angle, jnp.asarray(center, jnp.float32)))


def capsule_over(xy: jax.Array, radius, length, angle, center) -> jax.Array:
    """JAX form of ``capsule`` on any points ``xy`` (..., 2) mm (a grid with margins, say); traceable
    in every argument, so a scene can pose the capsule from its state inside jit."""
    c, s = jnp.cos(angle), jnp.sin(angle)
    dx, dy = xy[..., 0] - center[0], xy[..., 1] - center[1]
    along, across = c * dx + s * dy, -s * dx + c * dy
    beyond = jnp.maximum(jnp.abs(along) - 0.5 * length, 0.0)
    d2 = across * across + beyond * beyond
    inside = d2 < radius * radius
    return jnp.where(inside, radius - jnp.sqrt(jnp.maximum(radius * radius - d2, 0.0)), NO_SURFACE).astype(jnp.float32)


def rectangle_over(xy: jax.Array, half_extents, angle, center) -> jax.Array:
    """A flat rectangular face (half sides along / across ``angle``) lying on points ``xy`` (..., 2);
    JAX and traceable like ``capsule_over``: 0 on the face, ``NO_SURFACE`` off it."""
    c, s = jnp.cos(angle), jnp.sin(angle)
    dx, dy = xy[..., 0] - center[0], xy[..., 1] - center[1]
    along, across = c * dx + s * dy, -s * dx + c * dy
    inside = (jnp.abs(along) <= half_extents[0]) & (jnp.abs(across) <= half_extents[1])
    return jnp.where(inside, 0.0, NO_SURFACE).astype(jnp.float32)


def box_edge(profile: SensorProfile, angle: float = 0.0, offset: float = 0.0, tilt: float = np.deg2rad(5.0), edge_radius: float = 0.5) -> np.ndarray:
    """The straight edge of a box, tilted by ``tilt`` so the edge meets the gel first.

    The edge runs at ``angle`` from +x through the point ``offset`` mm along its normal; the box lies on
    the side of positive ``across``. The edge is rounded with ``edge_radius`` (a real edge is never
    perfectly sharp, and a sharp one would put a singular pressure on one grid line).
    """
    _positive(edge_radius=edge_radius)
    if not 0 <= tilt < np.pi / 2:  # a negative tilt turns the face down into the gel
        raise ValueError(f"tilt must lie in [0, pi/2) rad, got {tilt}")
    _, across = _along_across(*_grid(profile, (0.0, 0.0)), angle)
    across = across - offset
    slope = np.tan(tilt)
    # Rounded edge: a circle of edge_radius tangent to the tilted face, lowest point at across = 0.
    t = edge_radius * np.sin(tilt)
    round_part = edge_radius - np.sqrt(np.maximum(edge_radius**2 - across**2, 0.0))
    face_part = slope * (across - t) + (edge_radius - edge_radius * np.cos(tilt))
    h = np.where(across <= t, round_part, face_part)
    h = np.where(across < -edge_radius, NO_SURFACE, h)
    return h.astype(np.float32)


def flat_punch(profile: SensorProfile, radius: float, center=(0.0, 0.0)) -> np.ndarray:
    """A flat-ended cylindrical punch of ``radius`` standing on the face."""
    _positive(radius=radius)
    dx, dy = _grid(profile, center)
    return np.where(dx * dx + dy * dy <= radius * radius, 0.0, NO_SURFACE).astype(np.float32)


ANALYTIC = {"sphere": sphere, "cylinder": cylinder, "capsule": capsule, "box_edge": box_edge, "flat_punch": flat_punch}
