"""One touch, end to end: height field + rigid motion -> tractions, surface displacement, markers,
depth map, tactile image and force/torque. This is the one sensor model of the project: the dataset
and the MJX scenes both call ``sense``.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from fgcltp_jax.sensor import contact, heightfield, markers, render
from fgcltp_jax.sensor.motion import Motion, rigid_displacement
from fgcltp_jax.sensor.profiles import SensorProfile


@struct.dataclass
class Reading:
    """What the sensor sees in one frame (sensor frame: z out of the gel; mm, MPa, N, N mm)."""

    pressure: jax.Array  # (ny, nx) normal pressure on the gel
    traction: jax.Array  # (ny, nx, 2) tangential traction of the object on the gel
    displacement: jax.Array  # (ny, nx, 3) surface displacement (z < 0 is indentation)
    depth_map: jax.Array  # (ny, nx) indentation into the gel, mm (>= 0 under contact)
    contact_mask: jax.Array  # (ny, nx) bool
    stick_mask: jax.Array  # (ny, nx) bool, in contact and below the Coulomb limit
    markers: jax.Array  # (N, 3) deformed marker cloud = rest + marker_displacement
    marker_displacement: jax.Array  # (N, 3)
    wrench: jax.Array  # (6,) force (N) and torque about the face centre (N mm) exerted on the sensor
    image: jax.Array  # (H, W, 3) in [0, 1]
    normal_iterations: jax.Array
    tangential_iterations: jax.Array
    normal_residual: jax.Array  # mm


def wrench(profile: SensorProfile, pressure: jax.Array, traction: jax.Array) -> jax.Array:
    """Resultant force and moment about the face centre of the tractions on the gel face."""
    area = profile.cell_size**2
    xy = heightfield.grid_points(profile)
    fx, fy, fz = traction[..., 0] * area, traction[..., 1] * area, -pressure * area
    x, y = xy[..., 0], xy[..., 1]
    return jnp.stack([fx.sum(), fy.sum(), fz.sum(), (y * fz).sum(), (-x * fz).sum(), (x * fy - y * fx).sum()])


def sense(
    profile: SensorProfile,
    height: jax.Array,
    motion: Motion,
    warm: Reading | None = None,
    *,
    normal_tol: float = 1e-4,
    tangential_tol: float = 3e-4,
    tangential_max_iter: int = 300,
    tangential_compaction: tuple[int, float] | None = None,
) -> Reading:
    """One frame. Pure and shape-static; ``profile`` is static under jit. Inputs are not checked here
    (use ``simulate`` or ``check_inputs`` outside jit). ``warm``: a nearby reading (the previous frame
    of a sequence, the last control step of a scene; anything with its ``pressure`` and ``traction``
    fields will do) whose pressure and tractions start the solvers; the answer is the same to within
    the solvers' tolerances. (It saves iterations only where frames are close; docs/results.md.)
    ``normal_tol`` / ``tangential_tol`` / ``tangential_max_iter``: the solvers' stopping rules
    (``contact.solve_normal`` / ``solve_tangential``); the defaults are the dataset's. ``tangential_compaction``: how a vmapped
    batch of tangential solves is pooled (``contact.solve_tangential``; None: plain)."""
    k = contact.kernels_for(profile)
    surface = heightfield.posed(profile, height, motion)
    normal = contact.solve_normal(k, surface - motion.depth, init=None if warm is None else warm.pressure, tol=normal_tol)
    target = rigid_displacement(motion, heightfield.grid_points(profile))
    tangential = contact.solve_tangential(
        k, normal.pressure, target, profile.friction, init=None if warm is None else warm.traction,
        tol=tangential_tol, max_iter=tangential_max_iter, compaction=tangential_compaction,
    )
    displacement = jnp.concatenate([tangential.displacement, -normal.indentation[..., None]], axis=-1)
    marker_disp = markers.displacement_at_markers(profile, displacement)
    return Reading(
        pressure=normal.pressure,
        traction=tangential.traction,
        displacement=displacement,
        depth_map=normal.indentation,
        contact_mask=normal.pressure > 0,
        stick_mask=tangential.stick,
        markers=markers.rest_positions(profile) + marker_disp,
        marker_displacement=marker_disp,
        wrench=wrench(profile, normal.pressure, tangential.traction),
        image=render.render(profile, displacement),
        normal_iterations=normal.iterations,
        tangential_iterations=tangential.iterations,
        normal_residual=normal.residual,
    )


def check_inputs(profile: SensorProfile, height, motion: Motion) -> None:
    """Raise ValueError naming the problem with a height field or motion (host side, outside jit)."""
    h = np.asarray(height)
    if h.ndim < 2:
        raise ValueError(f"height field has shape {h.shape}; profile {profile.name!r} needs (..., {profile.grid[0]}, {profile.grid[1]})")
    heightfield.margin_of(profile, h.shape)
    if not np.issubdtype(h.dtype, np.floating):
        raise ValueError(f"height field must be floating point, got {h.dtype}")
    if np.isnan(h).any():
        raise ValueError(f"height field contains {int(np.isnan(h).sum())} NaN values; use +inf or NO_SURFACE for 'no object here'")
    if np.isneginf(h).any():
        raise ValueError("height field contains -inf")
    for name in ("depth", "slide", "twist", "twist_center"):
        value = np.asarray(getattr(motion, name))
        if not np.isfinite(value).all():
            raise ValueError(f"motion.{name} contains non-finite values")
    depth = np.asarray(motion.depth)
    if (depth < 0).any():
        raise ValueError(f"press depth must be >= 0 mm, got min {depth.min():.4g}")
    if (depth > profile.max_depth).any():
        raise ValueError(
            f"press depth {depth.max():.4g} mm is beyond what the {profile.thickness} mm gel of {profile.name!r} "
            f"takes (max_depth = {profile.max_depth:.3g} mm)"
        )
    lead = h.shape[:-2]
    if tuple(motion.lead_shape[: len(lead)]) != tuple(lead):
        raise ValueError(
            f"height fields have batch shape {lead}, but motion has leading shape {motion.lead_shape}: "
            "its leading axes must start with the height fields' batch axes"
        )
    # The object may not pass through the gel into the rigid backing: bound what each frame realises.
    reach = _deepest_indentation(profile, heightfield.clean(h), motion)
    if reach.size and reach.max() > profile.thickness:
        at = np.unravel_index(int(np.argmax(reach)), reach.shape)
        worst, press = float(reach[at]), float(np.broadcast_to(depth, reach.shape)[at])
        where = f"at {tuple(int(i) for i in at)} of the batch and frame axes: " if at else ""
        raise ValueError(
            f"{where}indentation {worst:.4g} mm is beyond the {profile.thickness} mm gel of {profile.name!r}: the press "
            f"depth ({press:.4g} mm) minus the lowest surface under the face ({press - worst:.4g} mm) must be at most "
            "the gel thickness (the object would pass through the gel into its backing)"
        )


@functools.lru_cache(maxsize=16)
def _reach_fn(profile: SensorProfile):
    per_frame = jax.vmap(lambda h, m: heightfield.deepest_indentation(profile, h, m), in_axes=(None, 0))
    return jax.jit(jax.vmap(per_frame))


def _deepest_indentation(profile: SensorProfile, h: np.ndarray, motion: Motion) -> np.ndarray:
    """(*B, *T) ``heightfield.deepest_indentation`` of every frame (host side, for ``check_inputs``)."""
    lead, shape = h.shape[:-2], motion.lead_shape
    b, t = int(np.prod(lead)), int(np.prod(shape[len(lead):]))
    fields = {
        name: np.broadcast_to(np.asarray(getattr(motion, name), np.float32), shape + tail).reshape((b, t) + tail)
        for name, tail in (("depth", ()), ("slide", (2,)), ("twist", ()), ("twist_center", (2,)))
    }
    reach = _reach_fn(profile)(h.reshape((b,) + h.shape[-2:]).astype(np.float32), Motion(**fields))
    return np.asarray(reach).reshape(shape)


def default_chunk() -> int | None:
    """Touches per vmapped chunk: small on CPU, where a working set that fits the caches beats one
    huge vectorised batch (chunk sizes compared in docs/results.md); the whole batch on accelerators."""
    return 32 if jax.default_backend() == "cpu" else None


def chunked(fn, xs, chunk: int | None):
    """vmap ``fn`` over the leading axis of ``xs``, ``chunk`` items at a time (None: all at once)."""
    n = jax.tree.leaves(xs)[0].shape[0]
    if chunk is None or n <= chunk:
        return jax.vmap(fn)(xs)
    return jax.lax.map(fn, xs, batch_size=chunk)


def sense_batch(profile: SensorProfile, heights: jax.Array, motions: Motion, chunk: int | None = -1) -> Reading:
    """``sense`` over a leading batch axis of heights (B, ny, nx) and motions (B,), pure and jit-able.

    ``chunk`` touches are vectorised at a time (``lax.map`` over chunks): -1 picks ``default_chunk()``,
    None vectorises the whole batch.
    """
    chunk = default_chunk() if chunk == -1 else chunk
    return chunked(lambda hm: sense(profile, hm[0], hm[1]), (heights, motions), chunk)


@functools.lru_cache(maxsize=64)
def _compiled(profile: SensorProfile, batch_axes: int, frame_axes: int):
    fn = lambda height, motion: sense(profile, height, motion)  # noqa: E731
    for _ in range(frame_axes):
        fn = jax.vmap(fn, in_axes=(None, 0))
    if batch_axes == 0:
        return jax.jit(fn)
    for _ in range(batch_axes - 1):
        fn = jax.vmap(fn, in_axes=(0, 0))
    return jax.jit(lambda heights, motion: chunked(lambda hm: fn(*hm), (heights, motion), default_chunk()))


def simulate(profile: SensorProfile, height, motion: Motion) -> Reading:
    """Checked, jitted sensing of any batch of touches.

    ``height`` is (*B, ny, nx); ``motion`` has leading shape (*B, *T): the height fields' batch axes
    first, then any frame axes that share a height field. The result has leading shape (*B, *T).
    """
    check_inputs(profile, height, motion)
    h = heightfield.clean(height)
    batch_axes = h.ndim - 2
    frame_axes = len(motion.lead_shape) - batch_axes
    return _compiled(profile, batch_axes, frame_axes)(jnp.asarray(h), motion)
