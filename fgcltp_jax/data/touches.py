"""Touches: where and how the sensor meets an object, and the object's height field in the sensor frame.

A touch (as in the paper's data collection) picks a random point on the object surface, approaches
it along a direction inside a ``cone_deg`` cone around the local normal, places that point at a random
spot of the face, and runs one primitive over ``frames`` frames, every one recorded:

* press: the depth ramps up to the target;
* slide: press in ``press_frames`` frames, then slide a random distance in a random direction;
* twist: press, then twist by a random angle of either sign about the contact point.

The host draws the pose and the motion (numpy, a fraction of a millisecond a touch); the dense
surface sample near the contact (``objects.surface.sample``), its move into the sensor frame
(``surface_in_sensor_frame``) and the height field (``sensor.heightfield.splat``) are JAX, batched
over touches on the accelerator.

The commanded depth is measured from first contact under the face at the start, but a slide or twist
brings in surface from beyond the face, which may lie lower (a tilted flat, the rim of a cup): the
touch then indents deeper than commanded, even through the gel. So every planned touch is checked
over its whole travelled window (``realised_depth``: the surface under the face at every frame) and a
pose that would go deeper than commanded (``too_deep``) is drawn again (``data.generate``).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from fgcltp_jax.objects import surface
from fgcltp_jax.objects.library import TactileObject
from fgcltp_jax.sensor import heightfield
from fgcltp_jax.sensor.motion import Motion, check_sequence
from fgcltp_jax.sensor.profiles import SensorProfile

PRIMITIVES: tuple[str, ...] = ("press", "slide", "twist")


@dataclasses.dataclass(frozen=True)
class TouchConfig:
    frames: int = 6
    press_frames: int = 3
    primitive_weights: tuple[float, float, float] = (1.0, 1.0, 1.0)  # press, slide, twist
    depth_range: tuple[float, float] = (0.2, 3.0)  # mm, clipped to the profile's max depth
    slide_range: tuple[float, float] = (0.3, 3.0)  # mm
    twist_range_deg: tuple[float, float] = (3.0, 15.0)  # magnitude; the sign is random
    cone_deg: float = 15.0
    offset_fraction: float = 0.3  # the contact point lands within +-30 % of the face's half-size
    points: int = 49152  # surface samples per touch (about 3.5 a height-field cell for gelstereo2)

    def __post_init__(self):
        check_sequence(self.frames, self.press_frames)
        if min(self.primitive_weights) < 0 or sum(self.primitive_weights) <= 0:
            raise ValueError(f"primitive_weights must be >= 0 and not all 0, got {self.primitive_weights}")
        if not 0 < self.depth_range[0] <= self.depth_range[1]:
            raise ValueError(f"depth_range must be 0 < low <= high, got {self.depth_range}")
        if not 0 <= self.cone_deg < 90:
            raise ValueError(f"cone_deg must lie in [0, 90), got {self.cone_deg}")

    def margin_cells(self, profile: SensorProfile) -> int:
        """Height-field margin that keeps object surface under the face through any slide or twist."""
        half_diag = 0.5 * float(np.hypot(*profile.face))
        reach = self.slide_range[1] + half_diag * np.deg2rad(self.twist_range_deg[1]) * 1.5 + 0.5
        return int(np.ceil(reach / profile.cell_size))

    def sample_radius(self, profile: SensorProfile) -> float:
        """Radius around the contact whose surface can come under the face (margin included)."""
        return 0.5 * float(np.hypot(*profile.face)) + self.margin_cells(profile) * profile.cell_size


@dataclasses.dataclass(frozen=True)
class TouchPlan:
    """Host-side description of one touch, ready for the batched JAX stages."""

    contact: np.ndarray  # (3,) float32 the touched surface point, object frame (mm)
    frame: np.ndarray  # (3, 3) float32 rows: the sensor's x, y and z (approach) axes in the object frame
    sample_seed: int  # seeds the JAX draw of the surface points
    motion: Motion  # leading shape (frames,)
    primitive: int  # index into PRIMITIVES
    contact_offset: np.ndarray  # (2,) where the chosen surface point sits on the face, mm
    approach_tilt_deg: float


def _perpendicular_basis(z: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    a = np.cross(z, helper)
    a /= np.linalg.norm(a)
    b = np.cross(z, a)
    yaw = rng.uniform(0.0, 2.0 * np.pi)
    return np.cos(yaw) * a + np.sin(yaw) * b, -np.sin(yaw) * a + np.cos(yaw) * b


def _tilted(direction: np.ndarray, max_deg: float, rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """A unit vector uniformly distributed (by solid angle) in a cone around ``direction``."""
    cos_max = np.cos(np.deg2rad(max_deg))
    cos_t = rng.uniform(cos_max, 1.0)
    sin_t = np.sqrt(max(0.0, 1.0 - cos_t * cos_t))
    u, v = _perpendicular_basis(direction, rng)
    phi = rng.uniform(0.0, 2.0 * np.pi)
    out = cos_t * direction + sin_t * (np.cos(phi) * u + np.sin(phi) * v)
    return out / np.linalg.norm(out), float(np.rad2deg(np.arccos(np.clip(cos_t, -1, 1))))


def _contact_point(obj: TactileObject, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    face = rng.choice(len(obj.face_areas), p=obj.face_areas / obj.face_areas.sum())
    a, b = rng.uniform(size=2)
    if a + b > 1:
        a, b = 1 - a, 1 - b
    tri = obj.vertices[obj.faces[face]]
    point = tri[0] + a * (tri[1] - tri[0]) + b * (tri[2] - tri[0])
    normal = obj.face_normals[face]
    if not obj.consistent_normals and np.dot(normal, point - obj.vertices.mean(axis=0)) < 0:
        normal = -normal  # scanned meshes: point away from the body
    return point, normal


def plan_touch(obj: TactileObject, profile: SensorProfile, config: TouchConfig, rng: np.random.Generator) -> TouchPlan:
    """Draw one touch of ``obj`` (host side, numpy); deterministic given ``rng``."""
    point, normal = _contact_point(obj, rng)
    # The sensor's +z points from the gel towards the object: against the (tilted) surface normal.
    approach, tilt = _tilted(-normal, config.cone_deg, rng)
    ex, ey = _perpendicular_basis(approach, rng)
    half = 0.5 * np.asarray(profile.face)
    offset = rng.uniform(-1.0, 1.0, 2) * config.offset_fraction * half
    sample_seed = int(rng.integers(2**32, dtype=np.uint64))

    weights = np.asarray(config.primitive_weights, float)
    primitive = int(rng.choice(3, p=weights / weights.sum()))
    depth = rng.uniform(config.depth_range[0], min(config.depth_range[1], profile.max_depth))
    frames, press_frames = config.frames, config.press_frames
    ramp = np.linspace(1.0 / press_frames, 1.0, press_frames)
    hold = np.linspace(1.0 / (frames - press_frames), 1.0, frames - press_frames)
    depth_seq = np.concatenate([depth * ramp, np.full(frames - press_frames, depth)])
    slide_seq = np.zeros((frames, 2))
    twist_seq = np.zeros(frames)
    if primitive == 0:
        depth_seq = depth * np.linspace(1.0 / frames, 1.0, frames)
    elif primitive == 1:
        angle = rng.uniform(0.0, 2.0 * np.pi)
        distance = rng.uniform(*config.slide_range)
        slide_seq[press_frames:] = hold[:, None] * distance * np.array([np.cos(angle), np.sin(angle)])
    else:
        magnitude = np.deg2rad(rng.uniform(*config.twist_range_deg))
        twist_seq[press_frames:] = hold * magnitude * rng.choice([-1.0, 1.0])
    # numpy fields (what Motion.make would broadcast): planning stays off the JAX dispatch path.
    f32 = lambda x: np.ascontiguousarray(x, np.float32)  # noqa: E731
    motion = Motion(depth=f32(depth_seq), slide=f32(slide_seq), twist=f32(twist_seq), twist_center=f32(np.broadcast_to(offset, (frames, 2))))
    return TouchPlan(
        contact=point.astype(np.float32), frame=np.stack([ex, ey, approach]).astype(np.float32), sample_seed=sample_seed,
        motion=motion, primitive=primitive, contact_offset=offset.astype(np.float32), approach_tilt_deg=tilt,
    )


def depth_tolerance(profile: SensorProfile) -> float:
    """mm a touch's realised indentation may exceed its commanded depth: a twentieth of a contact
    cell, finer than the splatted height field resolves the surface (its cells are means of a few
    samples). Far below the gel's room beyond ``max_depth``, so no accepted touch reaches the backing."""
    return 0.05 * profile.cell_size


def realised_depth(profile: SensorProfile, height: jax.Array, motion: Motion) -> jax.Array:
    """(frames,) the indentation each frame of a touch realises over its height field (with margin):
    ``heightfield.deepest_indentation``, the rule ``sensor.check_inputs`` bounds by the gel. Pure."""
    return jax.vmap(lambda m: heightfield.deepest_indentation(profile, height, m))(motion)


def too_deep(profile: SensorProfile, realised, commanded) -> np.ndarray:
    """Host side: (...,) bool, whether any frame of a touch (last axis) indents deeper than its
    commanded depth by more than ``depth_tolerance``."""
    return np.any(np.asarray(realised) > np.asarray(commanded) + depth_tolerance(profile), axis=-1)


def surface_in_sensor_frame(table: surface.SurfaceTable, obj, contact, frame, offset, sample_seed, radius: float, n_points: int) -> jax.Array:
    """(n_points, 3) surface samples of the touch in the sensor frame at first contact: the touched
    point at (offset, 0), z along the approach. Pure JAX; vmap it over the touches of a shard."""
    key = jax.random.key(sample_seed)
    points, _, _ = surface.sample(table, obj, contact, -frame[2], radius, n_points, key)
    rel = points - contact
    return jnp.stack([rel @ frame[0] + offset[0], rel @ frame[1] + offset[1], rel @ frame[2]], axis=-1)


def touch_points(table: surface.SurfaceTable, obj: int, plan: TouchPlan, profile: SensorProfile, config: TouchConfig) -> jax.Array:
    """The sensor-frame surface samples of one planned touch (a convenience for a single touch)."""
    return surface_in_sensor_frame(table, obj, plan.contact, plan.frame, plan.contact_offset, np.uint32(plan.sample_seed), config.sample_radius(profile), config.points)
