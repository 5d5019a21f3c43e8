"""Training-time augmentation of a batch, and the cloud kernel every batch goes through.

The array half of a ``TactileLoader`` batch: the marker clouds are rotated, thinned and unified, the
images rotated, in one jitted, vmapped kernel each (JAX on the default device), and the labels turned
with them (numpy, in the host half). ``points_from_markers`` is the same cloud kernel with neither
rotation nor dropout, for marker arrays that come from elsewhere (the scenes' finger pads): its clouds
equal the loader's.

Augmentation (``AugmentConfig``):

* ``marker_dropout``: that fraction of the markers (rounded, at most N - ``MIN_KEPT_MARKERS``) is
  marked lost (NaN) before unifying; ``unify`` interpolates from the remaining ones.
* ``rotation_deg``: an in-plane rotation by phi ~ U[-rotation_deg, rotation_deg] (or exactly
  ``rotation_deg`` with ``fixed_rotation``) about the face centre (the sensor-frame origin), applied to
  the rest *and* deformed markers, so it rotates the displacement field. The labels follow
  (``rotate_labels``): ``slide_deg + phi`` (mod 360), ``axis_deg + phi`` (mod 180), ``position_px``
  rotated about the image centre (in millimetres, so a non-square face is handled) and
  ``position_region`` recomputed from it; the image is rotated too (bilinear, edge pixels replicated)
  unless ``rotate_image=False``. Depth, twist sign, deformation shape, object class and texture are
  rotation invariant. **Rule for positions leaving the image:** a sample whose rotated contact
  centroid would fall outside the image is *not rotated* (phi = 0 for it, reported in the batch's
  ``rotation_deg``); labels are never clamped. Markers whose rotated rest position leaves the rest
  lattice's box are dropped (the unified frame stays the face's: its normalising box is pinned to the
  unrotated lattice by two anchor points that carry no displacement, ``Lattice``). ``area`` is kept:
  a contact near a corner may lose a little of its patch to that crop at non-right angles.

The random draws (which markers, which angle) are the loader's, seeded per sample (``data.loader``).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from fgcltp_jax.data.labels import REGION_GRID
from fgcltp_jax.sensor.unified import DISPLACEMENT_UNIT_MM, unify
from fgcltp_jax.shapes import padded_size, pad_rows

MIN_KEPT_MARKERS = 4
"""Marker dropout never leaves fewer markers than this (``unify`` needs 4)."""
_INSIDE_TOL_MM = 1e-3


@dataclasses.dataclass(frozen=True)
class AugmentConfig:
    marker_dropout: float = 0.0
    """Fraction of markers marked lost before unifying, in [0, 1)."""
    rotation_deg: float = 0.0
    """Maximum in-plane rotation (degrees, in [0, 180]) about the face centre."""
    fixed_rotation: bool = False
    """Rotate every sample by exactly ``rotation_deg`` (tests, ablations) instead of a uniform draw."""
    rotate_image: bool = True
    """Rotate the tactile image with the markers (keeps image, cloud and labels consistent)."""

    def __post_init__(self):
        if not 0.0 <= float(self.marker_dropout) < 1.0:
            raise ValueError(f"marker_dropout must lie in [0, 1), got {self.marker_dropout!r}")
        if not 0.0 <= float(self.rotation_deg) <= 180.0:
            raise ValueError(f"rotation_deg must lie in [0, 180], got {self.rotation_deg!r}")

    @property
    def rotates(self) -> bool:
        return float(self.rotation_deg) > 0.0

    def dropped_markers(self, num_markers: int) -> int:
        """How many of ``num_markers`` markers a sample loses."""
        return min(int(round(self.marker_dropout * num_markers)), num_markers - MIN_KEPT_MARKERS)

    def rotation_rad(self, u: float) -> float:
        """The rotation (radians) of a sample whose uniform draw in [-1, 1] is ``u``; 0 without rotation."""
        if not self.rotates:
            return 0.0
        return np.deg2rad(self.rotation_deg if self.fixed_rotation else self.rotation_deg * u)


@dataclasses.dataclass(frozen=True, eq=False)
class Lattice:
    """A sensor's rest marker lattice (N, 3) mm and what the cloud kernel needs of it: the box of its
    (x, y) and two anchors at the box's corners, which pin the unified frame to the unrotated lattice."""

    rest: np.ndarray
    box_lo: np.ndarray
    box_hi: np.ndarray
    anchors: np.ndarray

    @classmethod
    def from_rest(cls, rest) -> Lattice:
        rest = np.asarray(rest, np.float32)
        if rest.ndim != 2 or rest.shape[1] != 3:
            raise ValueError(f"the rest lattice must be (N, 3) mm, got shape {rest.shape}")
        if rest.shape[0] < MIN_KEPT_MARKERS:
            raise ValueError(f"the rest lattice has {rest.shape[0]} markers; unifying needs at least {MIN_KEPT_MARKERS}")
        lo, hi = rest[:, :2].min(axis=0), rest[:, :2].max(axis=0)
        return cls(rest=rest, box_lo=lo, box_hi=hi, anchors=np.array([[*lo, 0.0], [*hi, 0.0]], np.float32))

    @property
    def num_markers(self) -> int:
        return self.rest.shape[0]


# ------------------------------------------------------------------------------------------- kernels


@functools.lru_cache(maxsize=16)
def cloud_kernel(displacement_channels: bool) -> Callable:
    """jit(vmap(rotate + drop + unify)) of (rest, markers (B, N, 3), keep (B, N), angle (B,) rad,
    anchors, box_lo, box_hi) -> (B, 529, C); jax.jit keeps one compiled program per batch shape
    (``clouds`` pads a batch to ``shapes.padded_size``)."""

    def one(rest, markers, keep, angle, anchors, box_lo, box_hi):
        c, s = jnp.cos(angle), jnp.sin(angle)
        rot = jnp.array([[c, -s], [s, c]], jnp.float32)

        def rotate(p):
            return jnp.concatenate([p[:, :2] @ rot.T, p[:, 2:]], axis=-1)

        rest_r, deformed_r = rotate(rest), rotate(markers)
        inside = jnp.all((rest_r[:, :2] >= box_lo - _INSIDE_TOL_MM) & (rest_r[:, :2] <= box_hi + _INSIDE_TOL_MM), axis=-1)
        rest_r = jnp.where(inside[:, None], rest_r, jnp.nan)
        deformed_r = jnp.where((inside & keep)[:, None], deformed_r, jnp.nan)
        # The anchors pin the normalising box to the unrotated lattice; NaN deformed: never interpolated from.
        rest_all = jnp.concatenate([rest_r, anchors], axis=0)
        deformed_all = jnp.concatenate([deformed_r, jnp.full_like(anchors, jnp.nan)], axis=0)
        cloud = unify(rest_all, deformed_all)
        if displacement_channels:
            return jnp.concatenate([cloud.points, cloud.displacement / DISPLACEMENT_UNIT_MM], axis=-1)
        return cloud.points

    return jax.jit(jax.vmap(one, in_axes=(None, 0, 0, 0, None, None, None)))


@functools.lru_cache(maxsize=16)
def image_kernel(image_size: tuple[int, int], face: tuple[float, float]) -> Callable:
    """jit(vmap(rotate one uint8 image by ``angle`` about its centre)) -> float32 in [0, 1], bilinear,
    edges replicated; ``image_size`` (H, W) px, ``face`` (x width, y height) mm."""
    h, w = image_size
    fx, fy = face
    u = (np.arange(w) + 0.5) * fx / w - 0.5 * fx
    v = 0.5 * fy - (np.arange(h) + 0.5) * fy / h
    xx, yy = np.meshgrid(u, v)
    pix = jnp.asarray(np.stack([xx, yy], axis=-1), jnp.float32)  # (H, W, 2) pixel centres, mm

    def one(image, angle):
        img = image.astype(jnp.float32) / 255.0
        c, s = jnp.cos(angle), jnp.sin(angle)
        # source of output point p' is R^T p'
        sx = c * pix[..., 0] + s * pix[..., 1]
        sy = -s * pix[..., 0] + c * pix[..., 1]
        col = jnp.clip((sx / fx + 0.5) * w - 0.5, 0.0, w - 1.0)
        row = jnp.clip((0.5 - sy / fy) * h - 0.5, 0.0, h - 1.0)
        c0 = jnp.clip(jnp.floor(col), 0, w - 2).astype(jnp.int32)
        r0 = jnp.clip(jnp.floor(row), 0, h - 2).astype(jnp.int32)
        tc = (col - c0)[..., None]
        tr = (row - r0)[..., None]
        top = img[r0, c0] * (1 - tc) + img[r0, c0 + 1] * tc
        bottom = img[r0 + 1, c0] * (1 - tc) + img[r0 + 1, c0 + 1] * tc
        out = jnp.clip(top * (1 - tr) + bottom * tr, 0.0, 1.0)
        return jnp.where(angle == 0.0, img, out)

    return jax.jit(jax.vmap(one))


# ------------------------------------------------------------------------------------------ a batch


def clouds(lattice: Lattice, markers: np.ndarray, keep: np.ndarray, angle: np.ndarray, displacement_channels: bool) -> np.ndarray:
    """Unified clouds (B, 529, C) float32 of deformed ``markers`` (B, N, 3) on ``lattice``, keeping
    the markers ``keep`` (B, N) and rotated by ``angle`` (B,) float32 radians."""
    kernel = cloud_kernel(bool(displacement_channels))
    b = len(markers)
    size = padded_size(b)  # a short last batch reuses the full batches' program
    points = kernel(lattice.rest, pad_rows(markers, size), pad_rows(keep, size), pad_rows(angle, size), lattice.anchors, lattice.box_lo, lattice.box_hi)
    return np.asarray(points, np.float32)[:b]


def images(image_u8: np.ndarray, angle: np.ndarray, config: AugmentConfig, image_size: tuple[int, int], face: tuple[float, float]) -> np.ndarray:
    """Images (B, H, W, 3) float32 in [0, 1] of stored uint8 ones, rotated by ``angle`` (B,) radians
    where ``config`` rotates images."""
    if config.rotates and config.rotate_image and np.any(angle != 0.0):
        size = padded_size(len(image_u8))
        return np.asarray(image_kernel(image_size, face)(pad_rows(image_u8, size), pad_rows(angle, size)))[: len(image_u8)]
    return image_u8.astype(np.float32) * np.float32(1.0 / 255.0)


def points_from_markers(markers, rest, displacement_channels: bool = False) -> np.ndarray:
    """The unified cloud of deformed ``markers`` (N, 3) mm on the rest lattice ``rest`` (N, 3) mm, as
    the loader builds it without augmentation (no rotation, no dropout): (529, 3) xyz, or (529, 6)
    xyz and displacement / 10 mm with ``displacement_channels``. A batch (B, N, 3) gives (B, 529, C).

    ``rest`` is the sensor's own lattice (``profile.marker_rest()``, the dataset's ``marker_rest``):
    its box fixes the unified frame, as in the loader, so clouds of one sensor are comparable."""
    lattice = Lattice.from_rest(rest)
    m = np.asarray(markers, np.float32)
    one = m.ndim == 2
    batch = m[None] if one else m
    if batch.ndim != 3 or batch.shape[1:] != lattice.rest.shape:
        raise ValueError(f"markers must be (N, 3) or (B, N, 3) with N = {lattice.num_markers} (the rest lattice), got {m.shape}")
    keep = np.ones(batch.shape[:2], bool)
    angle = np.zeros(batch.shape[0], np.float32)
    points = clouds(lattice, batch, keep, angle, displacement_channels)
    return points[0] if one else points


def rotate_labels(labels: dict[str, np.ndarray], angle: np.ndarray, image_size: tuple[int, int], face: tuple[float, float]) -> np.ndarray:
    """Rotate the position / axis / slide labels of a batch ``labels`` in place by ``angle`` (B,)
    radians; returns the angles applied (0 where the rotated centroid would leave the image: such
    samples are not rotated)."""
    h, w = image_size
    fx, fy = face
    pos = labels["position_px"].astype(np.float64)
    valid = labels["position_valid"].astype(bool)
    x = (pos[:, 0] / w - 0.5) * fx
    y = (0.5 - pos[:, 1] / h) * fy
    c, s = np.cos(angle), np.sin(angle)
    u_new = ((c * x - s * y) / fx + 0.5) * w
    v_new = (0.5 - (s * x + c * y) / fy) * h
    inside = (u_new >= 0) & (u_new <= w) & (v_new >= 0) & (v_new <= h)
    angle = np.where(valid & ~inside, 0.0, angle)
    turned = angle != 0.0
    if not turned.any():
        return angle
    deg = np.rad2deg(angle)
    move = turned & valid
    new_pos = np.stack([u_new, v_new], axis=-1)
    labels["position_px"] = np.where(move[:, None], new_pos, pos).astype(np.float32)
    col = np.clip(np.floor(u_new / w * REGION_GRID), 0, REGION_GRID - 1)
    row = np.clip(np.floor(v_new / h * REGION_GRID), 0, REGION_GRID - 1)
    region = (row * REGION_GRID + col).astype(np.int8)
    labels["position_region"] = np.where(move, region, labels["position_region"]).astype(np.int8)
    for key, period in (("slide_deg", 360.0), ("axis_deg", 180.0)):
        old = labels[key].astype(np.float64)
        new = np.mod(old + deg, period)
        new = np.where(new >= period, 0.0, new)
        ok = labels[key.replace("_deg", "_valid")].astype(bool)
        labels[key] = np.where(turned & ok, new, old).astype(np.float32)
    return angle


__all__ = [
    "AugmentConfig", "Lattice", "MIN_KEPT_MARKERS", "cloud_kernel", "clouds", "image_kernel", "images",
    "points_from_markers", "rotate_labels",
]
