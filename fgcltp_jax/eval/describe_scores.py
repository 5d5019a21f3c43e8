"""The touch-to-text decoder (``eval.describe``) scored over a whole test split, slot by slot.

Every test touch is described; the decoded slot values are read back as labels
(``describe.record``) and compared with the touch's own:

* ``accuracy``: the paper's class of the decoded value against the true class (``labels.classes``,
  the same bins for every caption style, so a variant with finer numbers gains nothing from the
  finer grid alone) for depth, area, position, slide, twist, shape and texture, over the touches
  whose true class is valid (a decoded "no slide" counts as wrong for a touch that slides);
* ``presence``: for axis, slide and twist, how often the decoder states the clause exactly when the
  touch has it;
* ``error``: the decoded value's physical error (``zero_shot_regression.distance``) for depth, area,
  position, and for axis and slide where both state one.

Only touches in contact count (a description of no contact has no slots to decode).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from fgcltp_jax.data import labels, targets
from fgcltp_jax.eval.describe import decode_slots, record
from fgcltp_jax.eval.zero_shot import touch_embeddings
from fgcltp_jax.eval.zero_shot_regression import UNITS, distance

_TRUE_FIELDS = ("depth", "area", "position_px", "position_valid", "position_region", "axis_deg", "axis_valid", "slide_deg",
                "slide_valid", "twist_sign", "twist_valid", "shape", "shape_valid", "object_class", "texture", "texture_valid")
CLASS_SLOTS = ("depth", "area", "position", "slide", "twist", "shape", "texture")
PRESENCE_SLOTS = ("axis", "slide", "twist")


def _decoded_fields(slots: list[dict]) -> dict[str, np.ndarray]:
    records = [record(s) for s in slots]
    out = {n: np.asarray([getattr(r, n) for r in records]) for n in _TRUE_FIELDS if n != "position_px"}
    out["position"] = np.asarray([(s["pos_x"], s["pos_y"]) for s in slots], np.float64)
    return out


def score_descriptions(model, params, split: Mapping, tokenizer, image_size: Sequence[int], style: str | None = None) -> dict:
    """Slot-by-slot accuracy, presence and error of the decoded descriptions of a split's touches
    (``split``: ``eval.features.extract``'s dict, features and labels; ``image_size``: (H, W))."""
    contact = np.asarray(split["position_valid"], bool)
    if not contact.any():
        return {"count": 0}
    embeddings = touch_embeddings(model, params, split)[contact]
    decoded = decode_slots(model, params, tokenizer, embeddings, style)
    true = {k: np.asarray(split[k])[contact] for k in _TRUE_FIELDS}
    true["position"] = targets.position_fraction(true["position_px"], image_size)
    got = _decoded_fields(decoded)
    true_classes, got_classes = labels.classes(true), labels.classes(got)
    out: dict = {"count": len(decoded), "style": style or model.config.caption_style}
    for slot in CLASS_SLOTS:
        y, valid, _ = true_classes[slot]
        out[slot] = {"accuracy": float(np.mean(got_classes[slot][0][valid] == y[valid])) if valid.any() else float("nan"),
                     "count": int(valid.sum())}
    for slot in PRESENCE_SLOTS:
        out.setdefault(slot, {})["presence"] = float(np.mean(got[f"{slot}_valid"] == np.asarray(true[f"{slot}_valid"], bool)))
    for slot, key in (("depth", "depth"), ("area", "area"), ("position", "position"), ("axis", "axis_deg"), ("slide", "slide_deg")):
        both = np.ones(len(decoded), bool) if slot in ("depth", "area", "position") else got[f"{slot}_valid"] & np.asarray(true[f"{slot}_valid"], bool)
        error = distance(slot, got[key][both], np.asarray(true[key], np.float64)[both]) if both.any() else np.array([])
        out[slot].update({"error": float(error.mean()) if error.size else float("nan"), "unit": UNITS[slot]})
    return out
