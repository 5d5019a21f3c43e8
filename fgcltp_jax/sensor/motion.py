"""Rigid motions of an object against the gel: press, slide and twist, one frame or a sequence.

A ``Motion`` is the object's pose relative to the sensor base, measured from the moment of first
contact: it approaches by ``depth`` along -z, then slides by ``slide`` in the face plane and twists by
``twist`` (radians, counter-clockwise seen from the object, i.e. about +z) about ``twist_center``.
Fields may carry leading axes (frames, batch); the sensing functions take one frame and are vmapped.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct


@struct.dataclass
class Motion:
    depth: jax.Array  # () mm, press depth beyond first contact
    slide: jax.Array  # (2,) mm
    twist: jax.Array  # () rad, about +z
    twist_center: jax.Array  # (2,) mm, sensor frame

    @classmethod
    def make(cls, depth, slide=(0.0, 0.0), twist=0.0, twist_center=(0.0, 0.0)) -> "Motion":
        """Broadcast the fields to a common leading shape (a frame, a sequence, or a batch)."""
        depth = jnp.asarray(depth, jnp.float32)
        slide = jnp.asarray(slide, jnp.float32)
        twist = jnp.asarray(twist, jnp.float32)
        center = jnp.asarray(twist_center, jnp.float32)
        lead = jnp.broadcast_shapes(depth.shape, slide.shape[:-1], twist.shape, center.shape[:-1])
        return cls(
            depth=jnp.broadcast_to(depth, lead),
            slide=jnp.broadcast_to(slide, lead + (2,)),
            twist=jnp.broadcast_to(twist, lead),
            twist_center=jnp.broadcast_to(center, lead + (2,)),
        )

    @property
    def lead_shape(self) -> tuple[int, ...]:
        return tuple(self.depth.shape)


def check_sequence(frames: int, press_frames: int | None = None) -> None:
    """ValueError unless a sequence has a frame to press in and, with ``press_frames``, at least one
    frame after the press for the slide or twist (else the motion asked for would be dropped)."""
    if press_frames is None:
        if not frames >= 1:
            raise ValueError(f"a press needs frames >= 1, got {frames}")
    elif not 1 <= press_frames < frames:
        raise ValueError(
            f"need 1 <= press_frames < frames (the frames after the press carry the slide or twist), "
            f"got press_frames={press_frames} and frames={frames}"
        )


def press(depth: float, frames: int = 8) -> Motion:
    """Press from first contact to ``depth`` mm in ``frames`` equal steps (the last frame at ``depth``)."""
    check_sequence(frames)
    return Motion.make(depth=np.linspace(depth / frames, depth, frames))


def press_slide(depth: float, slide: tuple[float, float], frames: int = 8, press_frames: int = 4) -> Motion:
    """Press to ``depth``, then slide by ``slide`` (mm) over the remaining frames."""
    check_sequence(frames, press_frames)
    ramp = np.linspace(1.0 / press_frames, 1.0, press_frames)
    travel = np.linspace(1.0 / (frames - press_frames), 1.0, frames - press_frames)
    depth_seq = np.concatenate([depth * ramp, np.full(frames - press_frames, depth)])
    slide_seq = np.concatenate([np.zeros((press_frames, 2)), travel[:, None] * np.asarray(slide)[None]])
    return Motion.make(depth=depth_seq, slide=slide_seq)


def press_twist(
    depth: float, twist: float, frames: int = 8, press_frames: int = 4, center: tuple[float, float] = (0.0, 0.0)
) -> Motion:
    """Press to ``depth``, then twist by ``twist`` radians about ``center`` over the remaining frames."""
    check_sequence(frames, press_frames)
    ramp = np.linspace(1.0 / press_frames, 1.0, press_frames)
    turn = np.linspace(1.0 / (frames - press_frames), 1.0, frames - press_frames)
    depth_seq = np.concatenate([depth * ramp, np.full(frames - press_frames, depth)])
    twist_seq = np.concatenate([np.zeros(press_frames), twist * turn])
    return Motion.make(depth=depth_seq, twist=twist_seq, twist_center=center)


def rotation(angle: jax.Array) -> jax.Array:
    c, s = jnp.cos(angle), jnp.sin(angle)
    return jnp.array([[c, -s], [s, c]])


def material_points(motion: Motion, xy: jax.Array) -> jax.Array:
    """Where the object point now over ``xy`` (..., 2) sat at first contact (inverse rigid motion)."""
    rot_back = rotation(-motion.twist)
    rel = xy - motion.slide - motion.twist_center
    return rel @ rot_back.T + motion.twist_center


def rigid_displacement(motion: Motion, xy: jax.Array) -> jax.Array:
    """In-plane displacement (..., 2) of the object point now over ``xy`` since first contact."""
    return xy - material_points(motion, xy)
