"""Contact-state labels: the one place these rules live (the dataset, language and evaluation import it).

Every label is computed from what the sensor resolves — the marker cloud, the contact mask at the
grid's 0.4 mm (which the tactile image resolves) — plus the object's tags for shape and texture.
Invalid labels carry an explicit mask and NaN (floats), -1 (region) or 0 (twist sign), never a
silent 0 that reads as a value.

Definitions (sensor frame: x right, y up on the face, z out of the gel; angles in degrees):

* ``depth`` (mm): deepest marker indentation, ``-min(dz)`` over the markers, >= 0.
* ``area``: contact-mask area as a fraction of the face, in [0, 1].
* ``position_px`` (u, v): centroid of the contact mask in tactile-image pixels (u to the right,
  v down, pixel centres at +0.5); ``position_region``: 3 x 3 region of that centroid, row-major from
  the top-left of the image (0 = upper left, 4 = centre, 8 = lower right). Invalid without contact.
* ``axis_deg`` in [0, 180): principal axis of the in-contact marker cloud (SVD of the centred x, y
  of the markers whose cell is in contact). An axis has no sign, so it lives in [0, 180); the
  paper's 0–360 principal tokens are used on that half-range (token = the angle, rounded to the
  vocabulary's step). Invalid when fewer than ``MIN_AXIS_MARKERS`` markers touch or the singular-
  value ratio s1/s2 is below ``AXIS_RATIO_MIN`` = 2 (the paper's rule: a round patch has no axis).
* ``slide_deg`` in [0, 360): direction of the mean in-plane displacement of the in-contact markers
  (0 = +x, 90 = +y); invalid when that mean is shorter than ``SLIDE_MIN_MM``. It is a shear
  direction: a press on a tilted surface that drags the gel sideways has one too.
* ``twist``: rotation of the in-contact markers about their centroid,
  ``w = sum(r x u) / sum(|r|^2)`` (radians); ``twist_sign`` = +1 counter-clockwise seen from the object
  (about +z), -1 clockwise; invalid when ``|w| < TWIST_MIN_RAD`` or fewer than 3 markers touch.
* ``shape`` / ``texture``: indices into ``vocab.SHAPE_CLASSES`` / ``vocab.TEXTURE_CLASSES``, from the
  object's tags. ``texture_valid`` (``texture_resolvable``) is False where this sensor cannot see the
  texture: its period is below twice the marker pitch *and* below twice the finer of the image pixel
  and the contact grid the image is rendered from (e.g. an M3 thread, 0.5 mm pitch, on gelstereo2's
  0.41 mm grid), or the texture is untagged ("unknown"). "smooth" is always decidable.
* ``wrench``: force (N) and torque (N mm) on the sensor, from the simulation.

``LABEL_FIELDS`` names the labels, the one list of them (batches, descriptions, targets and the
evaluation take theirs from it): the fields of ``Labels`` except the measurements behind the flags
(``axis_ratio``, ``slide_mm``, ``twist_rad``, and the raw ``wrench``), then ``OBJECT_LABELS``.

Classes (probes, zero-shot, the qualitative captions; ``classes``):

=========  =====================================================================  ==========
task       classes                                                                valid when
=========  =====================================================================  ==========
depth      light < 0.5 mm <= shallow < 1.2 <= moderate < 2.2 <= deep               always
area       tiny < 0.02 <= small < 0.06 <= medium < 0.15 <= large (face fraction)   always
position   the 3 x 3 ``position_region`` (0 upper left ... 8 lower right)          contact
slide      8 sectors of 45 degrees centred on 0 (+x), 45, ..., 315                 slide valid
twist      clockwise, counter-clockwise                                            twist valid
shape      ``vocab.SHAPE_CLASSES``                                                 always
texture    ``vocab.TEXTURE_CLASSES``                                               texture_valid
=========  =====================================================================  ==========

The depth and area cut points sit near the quartiles of the default generator's contacts (median
depth 0.8 mm; median area 0.04, 90 % below 0.21).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from fgcltp_jax.objects.textures import Texture, resolvable_by
from fgcltp_jax.sensor import heightfield
from fgcltp_jax.sensor.profiles import SensorProfile

DEPTH_CLASSES = ("light", "shallow", "moderate", "deep")
DEPTH_CUTS_MM = (0.5, 1.2, 2.2)
AREA_CLASSES = ("tiny", "small", "medium", "large")
AREA_CUTS = (0.02, 0.06, 0.15)
SLIDE_CLASSES = ("right", "upper right", "up", "upper left", "left", "lower left", "down", "lower right")
TWIST_CLASSES = ("clockwise", "counter-clockwise")
REGION_CLASSES = ("upper left", "top", "upper right", "left", "centre", "right", "lower left", "bottom", "lower right")
AXIS_RATIO_MIN = 2.0
MIN_AXIS_MARKERS = 4
SLIDE_MIN_MM = 0.05
TWIST_MIN_RAD = 0.005
REGION_GRID = 3


def _measure():
    """A field of ``Labels`` that is a measurement behind a label (the number its flag thresholds, or
    the raw wrench), not a label: stored, but not part of ``LABEL_FIELDS``."""
    return struct.field(metadata={"label": False})


@struct.dataclass
class Labels:
    """The contact labels of one frame (``compute``), every field stored under its name."""

    depth: jax.Array
    area: jax.Array
    position_px: jax.Array  # (2,)
    position_region: jax.Array  # int32
    position_valid: jax.Array
    axis_deg: jax.Array
    axis_ratio: jax.Array = _measure()  # s1 / s2, behind axis_valid
    axis_valid: jax.Array
    slide_deg: jax.Array
    slide_mm: jax.Array = _measure()  # length of the mean in-contact displacement, behind slide_valid
    slide_valid: jax.Array
    twist_rad: jax.Array = _measure()  # behind twist_sign and twist_valid
    twist_sign: jax.Array  # int32
    twist_valid: jax.Array
    wrench: jax.Array = _measure()  # (6,)


# The label schema, named once: every list of label fields (the loader's batches, the descriptions'
# records, the evaluation's features) is this one or built from it.
CONTACT_LABELS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(Labels) if f.metadata.get("label", True))
"""The labels of the contact (``compute``)."""
OBJECT_LABELS: tuple[str, ...] = ("shape", "texture", "texture_valid")
"""The labels of the object touched, from its tags (``texture_valid``: ``texture_resolvable``)."""
LABEL_FIELDS: tuple[str, ...] = CONTACT_LABELS + OBJECT_LABELS
"""Every label of a sample, by its stored name: what a description, a class and a target are made of."""


def texture_resolvable(profile: SensorProfile, texture: Texture) -> bool:
    """Whether ``profile``'s markers or image can resolve ``texture`` (see the module notes)."""
    if texture.kind == "smooth":
        return True
    pixel = profile.face[0] / profile.image_size[1]
    return resolvable_by(texture, marker_pitch=profile.marker_pitch, pixel=pixel, cell=profile.cell_size) != "neither"


def markers_in_contact(profile: SensorProfile, contact_mask: jax.Array) -> jax.Array:
    """(N,) bool: the marker's rest position lies in a contact cell."""
    rest = jnp.asarray(profile.marker_rest()[:, :2], jnp.float32)
    index = heightfield.to_grid_index(profile, rest)
    r = jnp.clip(jnp.round(index[0]).astype(jnp.int32), 0, profile.grid[0] - 1)
    c = jnp.clip(jnp.round(index[1]).astype(jnp.int32), 0, profile.grid[1] - 1)
    return contact_mask[r, c]


def _angle_deg(v: jax.Array, period: float) -> jax.Array:
    return jnp.mod(jnp.rad2deg(jnp.arctan2(v[1], v[0])), period)


def compute(profile: SensorProfile, marker_displacement: jax.Array, contact_mask: jax.Array, wrench: jax.Array) -> Labels:
    """Labels of one frame from its clean marker displacement (N, 3), contact mask (ny, nx) and wrench."""
    nan = jnp.float32(jnp.nan)
    rest = jnp.asarray(profile.marker_rest(), jnp.float32)
    depth = jnp.maximum(-jnp.min(marker_displacement[:, 2]), 0.0)
    area = jnp.mean(contact_mask.astype(jnp.float32))

    # Position: centroid of the contact cells, in image pixels.
    cells = heightfield.grid_points(profile)
    weight = contact_mask.astype(jnp.float32)
    total = jnp.sum(weight)
    has_contact = total > 0
    centroid = jnp.sum(cells * weight[..., None], axis=(0, 1)) / jnp.maximum(total, 1.0)
    height_px, width_px = profile.image_size
    fx, fy = profile.face
    u = (centroid[0] / fx + 0.5) * width_px
    v = (0.5 - centroid[1] / fy) * height_px
    col = jnp.clip(jnp.floor(u / width_px * REGION_GRID), 0, REGION_GRID - 1)
    row = jnp.clip(jnp.floor(v / height_px * REGION_GRID), 0, REGION_GRID - 1)
    region = (row * REGION_GRID + col).astype(jnp.int32)

    touching = markers_in_contact(profile, contact_mask)
    count = jnp.sum(touching)
    w = touching.astype(jnp.float32)
    deformed_xy = rest[:, :2] + marker_displacement[:, :2]
    # Each in-contact marker weighs by its indentation: the lattice's discreteness then biases the axis
    # far less (long-cylinder figures, weighted and unweighted, in docs/results.md).
    depth_w = w * jnp.maximum(-marker_displacement[:, 2], 0.0)
    depth_w = depth_w / jnp.maximum(jnp.sum(depth_w), 1e-12)
    mean_xy = jnp.sum(deformed_xy * depth_w[:, None], axis=0)
    centred = (deformed_xy - mean_xy) * jnp.sqrt(depth_w)[:, None]
    # 2 x 2 weighted scatter matrix: its eigenvectors are the SVD's singular vectors.
    scatter = centred.T @ centred
    evals, evecs = jnp.linalg.eigh(scatter)
    s1, s2 = jnp.sqrt(jnp.maximum(evals[1], 0.0)), jnp.sqrt(jnp.maximum(evals[0], 0.0))
    ratio = s1 / jnp.maximum(s2, 1e-9)
    axis_valid = (count >= MIN_AXIS_MARKERS) & (ratio >= AXIS_RATIO_MIN)
    axis_deg = _angle_deg(evecs[:, 1], 180.0)

    mean_disp = jnp.sum(marker_displacement[:, :2] * w[:, None], axis=0) / jnp.maximum(count, 1)
    slide_mm = jnp.linalg.norm(mean_disp)
    slide_valid = (count >= 1) & (slide_mm >= SLIDE_MIN_MM)
    slide_deg = _angle_deg(mean_disp, 360.0)

    r = (rest[:, :2] - jnp.sum(rest[:, :2] * w[:, None], axis=0) / jnp.maximum(count, 1)) * w[:, None]
    rel_u = (marker_displacement[:, :2] - mean_disp) * w[:, None]
    twist = jnp.sum(r[:, 0] * rel_u[:, 1] - r[:, 1] * rel_u[:, 0]) / jnp.maximum(jnp.sum(r * r), 1e-9)
    twist_valid = (count >= 3) & (jnp.abs(twist) >= TWIST_MIN_RAD)

    return Labels(
        depth=depth,
        area=area,
        position_px=jnp.where(has_contact, jnp.stack([u, v]), nan),
        position_region=jnp.where(has_contact, region, -1),
        position_valid=has_contact,
        axis_deg=jnp.where(axis_valid, axis_deg, nan),
        axis_ratio=ratio,
        axis_valid=axis_valid,
        slide_deg=jnp.where(slide_valid, slide_deg, nan),
        slide_mm=slide_mm,
        slide_valid=slide_valid,
        twist_rad=jnp.where(twist_valid, twist, nan),
        twist_sign=jnp.where(twist_valid, jnp.sign(twist).astype(jnp.int32), 0),
        twist_valid=twist_valid,
        wrench=wrench,
    )


def bin_index(value, cuts) -> np.ndarray:
    """Class of ``value`` under increasing ``cuts`` (value < cuts[0] is class 0)."""
    return np.searchsorted(np.asarray(cuts, np.float64), np.asarray(value, np.float64), side="right").astype(np.int64)


def slide_sector(slide_deg) -> np.ndarray:
    """8 sectors of 45 degrees centred on 0, 45, ..., 315 (0 = +x)."""
    return (np.floor((np.mod(np.asarray(slide_deg, np.float64), 360.0) + 22.5) / 45.0).astype(np.int64)) % 8


def classes(sample) -> dict[str, tuple[np.ndarray, np.ndarray, tuple[str, ...]]]:
    """Per task: (class index (N,), valid (N,), class names), from stored label fields (numpy)."""
    from fgcltp_jax.objects import vocab

    n = np.asarray(sample["depth"]).shape
    always = np.ones(n, bool)
    slide_valid = np.asarray(sample["slide_valid"], bool)
    twist_valid = np.asarray(sample["twist_valid"], bool)
    position_valid = np.asarray(sample["position_valid"], bool)
    return {
        "shape": (np.asarray(sample["shape"], np.int64), always, vocab.SHAPE_CLASSES),
        "texture": (np.asarray(sample["texture"], np.int64), np.asarray(sample["texture_valid"], bool), vocab.TEXTURE_CLASSES),
        "depth": (bin_index(sample["depth"], DEPTH_CUTS_MM), always, DEPTH_CLASSES),
        "area": (bin_index(sample["area"], AREA_CUTS), always, AREA_CLASSES),
        "position": (np.where(position_valid, np.asarray(sample["position_region"], np.int64), -1), position_valid, REGION_CLASSES),
        "slide": (np.where(slide_valid, slide_sector(np.nan_to_num(np.asarray(sample["slide_deg"], np.float64))), -1), slide_valid, SLIDE_CLASSES),
        "twist": (np.where(twist_valid, (np.asarray(sample["twist_sign"]) > 0).astype(np.int64), -1), twist_valid, TWIST_CLASSES),
    }
