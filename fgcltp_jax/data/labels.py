"""Contact-state labels: the one place these rules live (the dataset, language and evaluation import it).

Every label is computed from what the sensor resolves — the marker cloud, the contact mask at the
grid's 0.4 mm (which the tactile image resolves) — plus the object's tags for its class and texture.
Invalid labels carry an explicit mask and NaN (floats), -1 (region, shape) or 0 (twist sign), never
a silent 0 that reads as a value.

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
* ``shape``: the deformation shape (paper III-B): the shape of the contact patch, an index into
  ``SHAPE_CLASSES`` (the rule below); -1 and ``shape_valid`` False without contact.
* ``object_class`` / ``texture``: indices into ``vocab.SHAPE_CLASSES`` (the object's own shape class,
  "sphere" ... "gear", "household") / ``vocab.TEXTURE_CLASSES``, from the object's tags (the task of
  the object class is called ``object``; the stored field ``object`` is the object's id).
  ``texture_valid`` (``texture_resolvable``) is False where this sensor cannot see the texture: its
  period is below twice the marker pitch *and* below twice the finer of the image pixel and the
  contact grid the image is rendered from (e.g. an M3 thread, 0.5 mm pitch, on gelstereo2's 0.41 mm
  grid), or the texture is untagged ("unknown"). "smooth" is always decidable.
* ``wrench``: force (N) and torque (N mm) on the sensor, from the simulation.

``LABEL_FIELDS`` names the labels, the one list of them (batches, descriptions, targets and the
evaluation take theirs from it): the fields of ``Labels`` except the measurements behind the flags
(``axis_ratio``, ``slide_mm``, ``twist_rad``, and the raw ``wrench``), then ``OBJECT_LABELS``.

Deformation shape (``contact_shape``; ``patch_measures`` gives the numbers behind it). The contact
mask is first closed (dilated, then eroded) by a square of half-side ``CLOSING_MM`` = 0.8 mm (2 cells
of gelstereo2), so that gaps up to 1.6 mm — a texture's grooves, the breaks the grid leaves in a thin
diagonal line — do not split a patch. On the closed mask:

* regions: its 8-connected components; one counts when it holds at least ``REGION_MIN_FRACTION`` =
  0.1 of the largest one's cells and at least ``REGION_MIN_CELLS`` = 3 cells (the largest always
  counts). Only counted regions enter the measures below;
* hole fraction: cells 4-connected to no cell of the face's edge and outside the regions (holes),
  over the filled area (regions plus holes);
* from the second moments of the filled patch, in mm^2, each cell a square (its own side^2 / 12
  added) with eigenvalues l1 >= l2: extent ``4 sqrt(l1)`` (a disc's diameter, 1.15 x a bar's
  length), elongation ``sqrt(l1 / l2)`` (an ellipse's or a bar's aspect ratio) and fill
  ``area / (4 pi sqrt(l1 l2))``: the area over that of the ellipse with the same moments, 1 for an
  ellipse, 0.955 for a rectangle, 0.83 for an equilateral triangle, lower for a cross, a star or an arc.

The class is the first rule that holds, in this order:

============  ==============================================================  =====================
class         rule                                                            e.g. (analytic press)
============  ==============================================================  =====================
multi-region  2 or more counted regions                                       two separate bumps
ring          hole fraction >= ``RING_HOLE_MIN`` = 0.1                         a washer, an annulus
point         extent < ``POINT_MAX_MM`` = 2.5 mm                              a pin tip, a light dot
line          elongation >= ``LINE_ELONGATION_MIN`` = 3                       a cylinder, an edge
irregular     fill < ``FILL_MIN`` = 0.75                                      a cross, a star, an arc
ellipse       elongation >= ``ELLIPSE_ELONGATION_MIN`` = 1.5                   an ellipsoid, a capsule
round         otherwise                                                       a sphere, a flat punch
============  ==============================================================  =====================

The line test comes before the fill test because a one-cell-wide diagonal line is a staircase that
fills its ellipse poorly; "irregular" is the paper's label for patterns that fit no class.

Classes (probes, zero-shot, the qualitative captions; ``classes``):

=========  =====================================================================  ==========
task       classes                                                                valid when
=========  =====================================================================  ==========
depth      light < 0.5 mm <= shallow < 1.2 <= moderate < 2.2 <= deep               always
area       tiny < 0.02 <= small < 0.06 <= medium < 0.15 <= large (face fraction)   always
position   the 3 x 3 ``position_region`` (0 upper left ... 8 lower right)          contact
slide      8 sectors of 45 degrees centred on 0 (+x), 45, ..., 315                 slide valid
twist      clockwise, counter-clockwise                                            twist valid
shape      ``SHAPE_CLASSES`` (the deformation shape above)                         contact
texture    ``vocab.TEXTURE_CLASSES``                                               texture_valid
object     ``vocab.SHAPE_CLASSES`` (the object's class, from its tags)             always
=========  =====================================================================  ==========

``PAPER_TASKS`` are the seven of the paper's Fig. 5 and Table III (every task but ``object``), in
its order; an average "over the tasks" is over these.

The depth and area cut points sit near the quartiles of the default generator's contacts (median
depth 0.8 mm; median area 0.04, 90 % below 0.21).
"""

from __future__ import annotations

import dataclasses
import functools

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
PAPER_TASKS = ("shape", "texture", "depth", "area", "position", "slide", "twist")

SHAPE_CLASSES = ("point", "round", "ellipse", "line", "ring", "multi-region", "irregular")
POINT_MAX_MM = 2.5
ELLIPSE_ELONGATION_MIN = 1.5
LINE_ELONGATION_MIN = 3.0
FILL_MIN = 0.75
RING_HOLE_MIN = 0.1
REGION_MIN_FRACTION = 0.1
REGION_MIN_CELLS = 3
CLOSING_MM = 0.8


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
    shape: jax.Array  # int32 index into SHAPE_CLASSES (-1 without contact)
    shape_valid: jax.Array
    wrench: jax.Array = _measure()  # (6,)


# The label schema, named once: every list of label fields (the loader's batches, the descriptions'
# records, the evaluation's features) is this one or built from it.
CONTACT_LABELS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(Labels) if f.metadata.get("label", True))
"""The labels of the contact (``compute``)."""
OBJECT_LABELS: tuple[str, ...] = ("object_class", "texture", "texture_valid")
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


def _run_min(label: jax.Array, mask: jax.Array, axis: int, none: int) -> jax.Array:
    """Every True cell of ``mask`` takes the least ``label`` of its run of True cells along ``axis``."""
    x, m = jnp.moveaxis(label, axis, 1), jnp.moveaxis(mask, axis, 1)
    run = jnp.cumsum(m & ~jnp.pad(m, ((0, 0), (1, 0)))[:, :-1], axis=1)  # a run's number along its line
    lines = jnp.arange(x.shape[0])[:, None]
    least = jnp.full((x.shape[0], x.shape[1] + 1), none, x.dtype).at[lines, run].min(x)
    return jnp.moveaxis(jnp.where(m, least[lines, run], none), 1, axis)


def component_labels(mask: jax.Array, diagonal: bool) -> jax.Array:
    """(H, W) int32: each True cell of ``mask`` labelled with the flat index of the first cell of its
    connected component (8-connected with ``diagonal``, else 4-connected); H * W on False cells.

    Each step takes the least label among a cell's neighbours, then along its whole row run and
    column run, then its label's own label (pointer jumping): a few steps for any compact patch,
    where neighbours alone would need as many as the patch is long."""
    h, w = mask.shape
    none = h * w
    start = jnp.where(mask, jnp.arange(none, dtype=jnp.int32).reshape(h, w), none)

    def step(state):
        label, _ = state
        pad = jnp.pad(label, 1, constant_values=none)
        near = [pad[1:-1, :-2], pad[1:-1, 2:], pad[:-2, 1:-1], pad[2:, 1:-1]]
        if diagonal:
            near += [pad[:-2, :-2], pad[:-2, 2:], pad[2:, :-2], pad[2:, 2:]]
        new = jnp.where(mask, functools.reduce(jnp.minimum, near, label), none)
        new = _run_min(_run_min(new, mask, 1, none), mask, 0, none).reshape(-1)
        new = jnp.where(new < none, new[jnp.minimum(new, none - 1)], none).reshape(h, w)
        return new, jnp.any(new != label)

    label, _ = jax.lax.while_loop(lambda state: state[1], step, (start, jnp.asarray(True)))
    return label


def _dilate(mask: jax.Array, k: int, outside: bool) -> jax.Array:
    """Binary dilation by a (2k + 1)^2 square (separable: rows, then columns); ``outside`` beyond the edge."""
    for axis in (0, 1):
        n = mask.shape[axis]
        pad = jnp.pad(mask, [(k, k) if a == axis else (0, 0) for a in (0, 1)], constant_values=outside)
        mask = functools.reduce(jnp.logical_or, [jax.lax.slice_in_dim(pad, i, i + n, axis=axis) for i in range(2 * k + 1)])
    return mask


def close_patch(profile: SensorProfile, contact_mask: jax.Array) -> jax.Array:
    """``contact_mask`` closed by a square of half-side ``CLOSING_MM`` (rounded to cells): gaps up to
    twice that (a texture's grooves, the grid's breaks in a thin diagonal line) are bridged. Beyond the face
    counts as contact in the erosion, so a patch that reaches the edge keeps its edge cells."""
    k = max(1, round(CLOSING_MM / profile.cell_size))
    return ~_dilate(~_dilate(contact_mask, k, outside=False), k, outside=False)


@struct.dataclass
class PatchMeasures:
    """The measurements behind the deformation-shape class of one contact mask (``patch_measures``)."""

    regions: jax.Array  # int32: connected contact regions that count (module notes)
    hole_fraction: jax.Array  # enclosed non-contact area / filled area of the counted regions
    extent_mm: jax.Array  # 4 sqrt(l1): the patch's length along its major axis (a disc's diameter)
    elongation: jax.Array  # sqrt(l1 / l2): an ellipse's or a bar's aspect ratio
    fill: jax.Array  # area / (4 pi sqrt(l1 l2)): 1 for an ellipse, about 0.95 for a bar, less for a cross


def patch_measures(profile: SensorProfile, contact_mask: jax.Array) -> PatchMeasures:
    """Regions, hole, extent, elongation and fill of ``contact_mask`` (ny, nx) (module notes), all of
    the closed mask (``close_patch``); the moments l1 >= l2 (mm^2) are those of the regions that
    count with their holes filled."""
    mask = jnp.asarray(contact_mask, bool)
    if mask.shape != tuple(profile.grid):
        raise ValueError(f"contact mask must be the profile's grid {tuple(profile.grid)}, got shape {mask.shape}")
    mask = close_patch(profile, mask)
    cells = mask.size
    # 8-connected contact regions, each weighed by its cell count (background cells share slot `cells`).
    region = component_labels(mask, diagonal=True)
    sizes = jnp.zeros(cells + 1, jnp.int32).at[region.reshape(-1)].add(1)[:cells]
    largest = jnp.max(sizes)
    need = jnp.minimum(largest, jnp.maximum(jnp.ceil(REGION_MIN_FRACTION * largest), REGION_MIN_CELLS))
    counted = sizes >= jnp.maximum(need, 1)
    kept = mask & counted[jnp.minimum(region, cells - 1)]
    # Holes: non-contact cells 4-connected to no cell of the face's edge (the dual of 8-connected contact).
    gap = component_labels(~kept, diagonal=False)
    edge = jnp.concatenate([gap[0], gap[-1], gap[:, 0], gap[:, -1]])
    outside = jnp.zeros(cells + 1, bool).at[edge].set(True)
    hole = ~kept & ~outside[gap]
    filled = kept | hole
    weight = filled.astype(jnp.float32)
    n = jnp.maximum(jnp.sum(weight), 1.0)
    xy = heightfield.grid_points(profile)
    mean = jnp.sum(xy * weight[..., None], axis=(0, 1)) / n
    d = (xy - mean) * weight[..., None]
    # A cell is a square, not a point: its own second moment (side^2 / 12) makes a one-cell patch 1.15 cells long.
    cov = jnp.einsum("ijk,ijl->kl", d, xy - mean) / n + jnp.eye(2) * profile.cell_size**2 / 12.0
    l2, l1 = jnp.linalg.eigvalsh(cov)
    l2 = jnp.maximum(l2, 1e-12)
    return PatchMeasures(
        regions=jnp.sum(counted).astype(jnp.int32),
        hole_fraction=jnp.sum(hole) / n,
        extent_mm=4.0 * jnp.sqrt(l1),
        elongation=jnp.sqrt(l1 / l2),
        fill=n * profile.cell_size**2 / (4.0 * jnp.pi * jnp.sqrt(l1 * l2)),
    )


def shape_class(measures: PatchMeasures) -> jax.Array:
    """int32 index into ``SHAPE_CLASSES`` of a patch's measures, by the first rule that holds (module notes)."""
    m = measures
    rules = (
        (m.regions >= 2, "multi-region"),
        (m.hole_fraction >= RING_HOLE_MIN, "ring"),
        (m.extent_mm < POINT_MAX_MM, "point"),
        # A line before the fill test: a one-cell-wide diagonal line is a staircase that fills its ellipse poorly.
        (m.elongation >= LINE_ELONGATION_MIN, "line"),
        (m.fill < FILL_MIN, "irregular"),
        (m.elongation >= ELLIPSE_ELONGATION_MIN, "ellipse"),
    )
    out = jnp.asarray(SHAPE_CLASSES.index("round"))
    for holds, name in reversed(rules):  # the first rule that holds wins
        out = jnp.where(holds, SHAPE_CLASSES.index(name), out)
    return out.astype(jnp.int32)


def contact_shape(profile: SensorProfile, contact_mask: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(index into ``SHAPE_CLASSES``, valid) of the deformation shape of ``contact_mask``; without
    contact (-1, False)."""
    valid = jnp.any(contact_mask)
    return jnp.where(valid, shape_class(patch_measures(profile, contact_mask)), -1).astype(jnp.int32), valid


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
    region = region_index(u / width_px, v / height_px)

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
    shape, shape_valid = contact_shape(profile, contact_mask)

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
        shape=shape,
        shape_valid=shape_valid,
        wrench=wrench,
    )


def region_index(u, v):
    """The 3 x 3 ``position_region`` of normalised image coordinates (u right, v down, in [0, 1]), int32:
    a jax array for jax inputs (the label pass), numpy for host values (decoded slots), where a jax call a
    value would cost a device dispatch each."""
    xp = jnp if isinstance(u, jax.Array) or isinstance(v, jax.Array) else np
    col = xp.clip(xp.floor(xp.asarray(u) * REGION_GRID), 0, REGION_GRID - 1)
    row = xp.clip(xp.floor(xp.asarray(v) * REGION_GRID), 0, REGION_GRID - 1)
    return (row * REGION_GRID + col).astype(xp.int32)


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
    shape_valid = np.asarray(sample["shape_valid"], bool)
    return {
        "shape": (np.where(shape_valid, np.asarray(sample["shape"], np.int64), -1), shape_valid, SHAPE_CLASSES),
        "texture": (np.asarray(sample["texture"], np.int64), np.asarray(sample["texture_valid"], bool), vocab.TEXTURE_CLASSES),
        "depth": (bin_index(sample["depth"], DEPTH_CUTS_MM), always, DEPTH_CLASSES),
        "area": (bin_index(sample["area"], AREA_CUTS), always, AREA_CLASSES),
        "position": (np.where(position_valid, np.asarray(sample["position_region"], np.int64), -1), position_valid, REGION_CLASSES),
        "slide": (np.where(slide_valid, slide_sector(np.nan_to_num(np.asarray(sample["slide_deg"], np.float64))), -1), slide_valid, SLIDE_CLASSES),
        "twist": (np.where(twist_valid, (np.asarray(sample["twist_sign"]) > 0).astype(np.int64), -1), twist_valid, TWIST_CLASSES),
        "object": (np.asarray(sample["object_class"], np.int64), always, vocab.SHAPE_CLASSES),
    }
