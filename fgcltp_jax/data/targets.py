"""Regression targets normalised to [0, 1]: the one place this rule lives (loader, heads, evaluation).

Each sample's labels (``data.labels`` conventions, the fields ``generate.fields`` stores) become a
vector of ``K = len(REGRESSION_TARGETS)`` numbers in [0, 1] plus a validity mask:

============= =========================== ========================= ==================
target        from                        encoding                  valid when
============= =========================== ========================= ==================
``depth``     ``depth`` (mm)              ``clip(depth / 4, 0, 1)`` always
``area``      ``area`` (fraction of face) as is (clipped to [0, 1]) always
``pos_x``     ``position_px[0]`` = u (px) ``u / W``                 ``position_valid``
``pos_y``     ``position_px[1]`` = v (px) ``v / H``                 ``position_valid``
``axis_cos``  ``axis_deg`` = theta        ``(1 + cos 2 theta) / 2`` ``axis_valid``
``axis_sin``  ``axis_deg`` = theta        ``(1 + sin 2 theta) / 2`` ``axis_valid``
``slide_cos`` ``slide_deg`` = phi         ``(1 + cos phi) / 2``     ``slide_valid``
``slide_sin`` ``slide_deg`` = phi         ``(1 + sin phi) / 2``     ``slide_valid``
============= =========================== ========================= ==================

* ``image_size`` is (H, W) of the tactile image, as everywhere in the project (``profile.image_size``).
* An axis has no sign (period 180 degrees), so it is encoded by its doubled angle: axes of 1 and 179
  degrees are neighbours in target space, as they are physically. The slide direction has period 360.
* Depth is clipped at ``DEPTH_SCALE_MM`` = 4 mm (deeper presses decode to 4 mm).
* Invalid entries hold 0.0 (finite, so a masked loss has finite gradients) and must be ignored through
  ``valid``; they carry no value.

:func:`decode_targets` inverts the encoding (for predictions too: it takes any values, the angles come
from ``atan2`` of the centred pair, so predictions need not lie on the circle).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from fgcltp_jax.data.labels import LABEL_FIELDS

REGRESSION_TARGETS: tuple[str, ...] = (
    "depth", "area", "pos_x", "pos_y", "axis_cos", "axis_sin", "slide_cos", "slide_sin",
)
NUM_TARGETS = len(REGRESSION_TARGETS)
DEPTH_SCALE_MM = 4.0

# Which label each target encodes, and which label mask validates it (None: always valid).
TARGET_SOURCES: dict[str, str] = {
    "depth": "depth", "area": "area", "pos_x": "position_px", "pos_y": "position_px",
    "axis_cos": "axis_deg", "axis_sin": "axis_deg", "slide_cos": "slide_deg", "slide_sin": "slide_deg",
}
TARGET_MASKS: dict[str, str | None] = {
    "depth": None, "area": None,
    "pos_x": "position_valid", "pos_y": "position_valid",
    "axis_cos": "axis_valid", "axis_sin": "axis_valid",
    "slide_cos": "slide_valid", "slide_sin": "slide_valid",
}
TARGET_INDEX: dict[str, int] = {name: i for i, name in enumerate(REGRESSION_TARGETS)}

_READS = {*TARGET_SOURCES.values(), *(m for m in TARGET_MASKS.values() if m is not None)}
assert _READS <= set(LABEL_FIELDS), f"targets read fields that are no labels: {_READS - set(LABEL_FIELDS)}"
REQUIRED_LABELS: tuple[str, ...] = tuple(f for f in LABEL_FIELDS if f in _READS)
"""The label fields the targets are made of (``labels.LABEL_FIELDS`` order)."""


def _image_hw(image_size: Sequence[int]) -> tuple[float, float]:
    h, w = (float(x) for x in image_size)
    if not (h > 0 and w > 0):
        raise ValueError(f"image_size must be (H, W) with positive sides, got {tuple(image_size)!r}")
    return h, w


def position_fraction(position_px, image_size: Sequence[int]) -> np.ndarray:
    """Contact positions (..., 2) in pixels (u right, v down) as fractions of the image, (u / W, v / H):
    the one normalisation of position (targets, captions' numbers, the evaluation's errors)."""
    h, w = _image_hw(image_size)
    return np.asarray(position_px, np.float64) / np.array([w, h])


def targets_from_labels(batch: Mapping[str, np.ndarray], image_size: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """``(targets (B, K) float32 in [0, 1], valid (B, K) bool)`` from a batch of label arrays.

    ``batch`` holds at least ``depth``, ``area`` (B,), ``position_px`` (B, 2), ``axis_deg``,
    ``slide_deg`` (B,) and the masks ``position_valid``, ``axis_valid``, ``slide_valid`` (B,).
    """
    missing = [k for k in REQUIRED_LABELS if k not in batch]
    if missing:
        raise KeyError(f"targets_from_labels: missing label field(s) {missing}")
    depth = np.asarray(batch["depth"], np.float64).reshape(-1)
    b = depth.shape[0]
    area = np.asarray(batch["area"], np.float64).reshape(b)
    pos = position_fraction(np.asarray(batch["position_px"], np.float64).reshape(b, 2), image_size)
    axis = np.deg2rad(np.asarray(batch["axis_deg"], np.float64).reshape(b))
    slide = np.deg2rad(np.asarray(batch["slide_deg"], np.float64).reshape(b))
    masks = {k: np.asarray(batch[k]).reshape(b).astype(bool) for k in ("position_valid", "axis_valid", "slide_valid")}

    columns = {
        "depth": np.clip(depth / DEPTH_SCALE_MM, 0.0, 1.0),
        "area": np.clip(area, 0.0, 1.0),
        "pos_x": pos[:, 0],
        "pos_y": pos[:, 1],
        "axis_cos": 0.5 * (1.0 + np.cos(2.0 * axis)),
        "axis_sin": 0.5 * (1.0 + np.sin(2.0 * axis)),
        "slide_cos": 0.5 * (1.0 + np.cos(slide)),
        "slide_sin": 0.5 * (1.0 + np.sin(slide)),
    }
    valid = np.stack(
        [np.ones(b, bool) if TARGET_MASKS[n] is None else masks[TARGET_MASKS[n]] for n in REGRESSION_TARGETS], axis=-1
    )
    targets = np.stack([columns[n] for n in REGRESSION_TARGETS], axis=-1)
    valid &= np.isfinite(targets)  # a NaN label under a True flag would be a data bug; never pass it on
    targets = np.where(valid, np.clip(targets, 0.0, 1.0), 0.0)
    return targets.astype(np.float32), valid


def decode_targets(targets: np.ndarray, image_size: Sequence[int] | None = None) -> dict[str, np.ndarray]:
    """Physical values of targets (or predictions) ``(..., K)``, as float64 arrays of shape ``(...)``.

    Keys: ``depth`` (mm), ``area``, ``position_frac`` (..., 2) = (u/W, v/H), ``position_px`` (..., 2)
    (only with ``image_size`` = (H, W)), ``axis_deg`` in [0, 180), ``slide_deg`` in [0, 360).
    Validity is not decoded: keep the ``valid`` mask of :func:`targets_from_labels`.
    """
    t = np.asarray(targets, np.float64)
    if t.shape[-1:] != (NUM_TARGETS,):
        raise ValueError(f"targets must end in an axis of {NUM_TARGETS} ({', '.join(REGRESSION_TARGETS)}), got {t.shape}")
    col = lambda name: t[..., TARGET_INDEX[name]]  # noqa: E731
    frac = np.stack([col("pos_x"), col("pos_y")], axis=-1)
    axis = np.mod(0.5 * np.rad2deg(np.arctan2(2.0 * col("axis_sin") - 1.0, 2.0 * col("axis_cos") - 1.0)), 180.0)
    slide = np.mod(np.rad2deg(np.arctan2(2.0 * col("slide_sin") - 1.0, 2.0 * col("slide_cos") - 1.0)), 360.0)
    out = {
        "depth": col("depth") * DEPTH_SCALE_MM,
        "area": col("area").copy(),
        "position_frac": frac,
        # mod can round up to the period itself for tiny negative angles
        "axis_deg": np.where(axis >= 180.0, 0.0, axis),
        "slide_deg": np.where(slide >= 360.0, 0.0, slide),
    }
    if image_size is not None:
        h, w = _image_hw(image_size)
        out["position_px"] = frac * np.array([w, h])
    return out
