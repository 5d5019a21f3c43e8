"""Touch to text: decode a description slot by slot by text-embedding retrieval.

For every attribute ("slot") a set of candidate captions is built that differ *only in that slot*
(the other slots stay at a fixed neutral base: a smooth-less irregular object pressed ``<depth_0.8>``
at the centre with a ``<area_0.04>`` area and no motion clause), rendered by ``language.describe`` in
the run's caption style:

============  ===================================================================================
slot          candidates
============  ===================================================================================
depth         every ``<depth_*>`` bin (tokens, numbers); the 4 adverbs (words)
area          every ``<area_*>`` bin (tokens, numbers); the 4 size words (words)
pos_x, pos_y  every ``<pos_x_*>`` / ``<pos_y_*>`` bin (tokens, numbers; the other coordinate at 0.5)
position      the 9 regions (words style only, which has no coordinates)
axis          ``<principal_0>`` ... ``<principal_175>`` (4 axis words) or no axis clause
slide         every ``<slide_*>`` bin (8 direction words) or no slide clause
twist         clockwise, counter-clockwise, or no twist clause
shape         every deformation shape (``labels.SHAPE_CLASSES``, ``language.SHAPE_WORDS``)
texture       every resolvable texture word (``unknown`` excluded) or none stated
============  ===================================================================================

The object's class (the ``object`` task) is in no caption, so it has no slot.

Candidates whose captions coincide (e.g. depth bins sharing a word) are merged, keeping the value
nearest the middle of the group. Each slot takes the candidate whose L2-normalised text embedding has
the highest cosine with the touch's embedding, and the sentence is ``language.describe`` of the chosen
values (so it is grammatical and in the same style as the training captions). All candidate
embeddings are computed once per (model, params, style) in jitted batches of 128 and cached.

``describe_touch(model, params, tokenizer, touch, style=None)``: ``touch`` is one embedding (D,), a
(B, D) array, or a loader-like batch dict (``points``, or ``image`` for image2d). Returns
``(sentence, slots)`` for one touch, a list of them for B > 1. ``slots``: ``depth`` (mm bin value),
``area`` (fraction), ``pos_x`` / ``pos_y`` (normalised image coordinates, u right, v down),
``position`` (region name), ``axis`` / ``slide`` (degrees or None), ``twist`` ("clockwise" /
"counter-clockwise" / None), ``shape`` (a ``labels.SHAPE_CLASSES`` name), ``texture`` (name or None),
and ``scores`` (each slot's cosine). ``describe_many(model, params, tokenizer, embeddings, style=None)``
decodes (B, D) embeddings and always returns a list; ``decode_slots`` (same arguments) returns the slots
alone, one product a slot for the whole batch and no sentence rendered.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from fgcltp_jax.data import labels, language
from fgcltp_jax.objects import vocab
from fgcltp_jax.text import numeric_tokens
from fgcltp_jax.eval.zero_shot import embed_texts, embed_touches, normalize

IMAGE_SIZE = (100, 100)  # (H, W): any size works, positions are normalised by it
_CACHE: list[tuple[Any, Any, str, dict]] = []
_CACHE_SIZE = 4


BASE: dict[str, Any] = {
    "depth": 0.8, "area": 0.04, "pos_x": 0.5, "pos_y": 0.5, "position": None, "axis": None, "slide": None,
    "twist": None, "shape": "irregular", "texture": None,
}


def record(slots: dict[str, Any]) -> language.LabelRecord:
    """The ``LabelRecord`` of decoded slot values (``IMAGE_SIZE`` pixels)."""
    h, w = IMAGE_SIZE
    u, v = float(slots["pos_x"]), float(slots["pos_y"])
    region = labels.REGION_CLASSES.index(slots["position"]) if slots.get("position") else int(labels.region_index(u, v))
    twist = slots["twist"]
    tex = slots["texture"]
    return language.LabelRecord(
        depth=float(slots["depth"]), area=float(slots["area"]), position_px=(u * w, v * h), position_valid=True,
        position_region=region, axis_deg=float("nan") if slots["axis"] is None else float(slots["axis"]),
        axis_valid=slots["axis"] is not None, slide_deg=float("nan") if slots["slide"] is None else float(slots["slide"]),
        slide_valid=slots["slide"] is not None, twist_sign=0 if twist is None else (1 if twist == "counter-clockwise" else -1),
        twist_valid=twist is not None, shape=labels.SHAPE_CLASSES.index(slots["shape"]), shape_valid=True,
        object_class=vocab.SHAPE_CLASSES.index("irregular"),  # no caption names it: any class gives the same sentence
        texture=vocab.TEXTURE_CLASSES.index(tex) if tex else vocab.TEXTURE_CLASSES.index("unknown"), texture_valid=tex is not None,
    )


def sentence(slots: dict[str, Any], style: str) -> str:
    return language.describe(record(slots), style, IMAGE_SIZE)


def _values(kind: str) -> list[float]:
    return list(numeric_tokens.KINDS[kind].values())


def slot_values(style: str) -> dict[str, list]:
    """The candidate values of every slot in ``style`` (before merging equal captions)."""
    language.check_style(style)
    out: dict[str, list] = {
        "depth": _values("depth"),
        "area": _values("area"),
        "axis": [None] + [v for v in _values("principal") if v < 180.0],
        "slide": [None] + _values("slide"),
        "twist": [None, *labels.TWIST_CLASSES],
        "shape": list(labels.SHAPE_CLASSES),
        "texture": [None] + [t for t in vocab.TEXTURE_CLASSES if t != "unknown"],
    }
    if style == "words":
        out["position"] = list(labels.REGION_CLASSES)
    else:
        out["pos_x"] = _values("pos_x")
        out["pos_y"] = _values("pos_y")
    return out


def candidates(style: str) -> dict[str, tuple[list, list[str]]]:
    """Per slot: (values, captions), one distinct caption per value (module notes)."""
    out = {}
    for slot, values in slot_values(style).items():
        groups: dict[str, list] = {}
        for value in values:
            groups.setdefault(sentence({**BASE, slot: value}, style), []).append(value)
        vals, caps = [], []
        for caption, members in groups.items():
            vals.append(members[len(members) // 2])
            caps.append(caption)
        out[slot] = (vals, caps)
    return out


def _bank(model, params, tokenizer, style: str) -> dict:
    for m, p, s, bank in _CACHE:
        if m is model and p is params and s == style:
            return bank
    cands = candidates(style)
    order = [(slot, i) for slot, (vals, _) in cands.items() for i in range(len(vals))]
    texts = [cands[slot][1][i] for slot, i in order]
    emb = embed_texts(model, params, tokenizer, texts, max_length=64)
    bank, start = {}, 0
    for slot, (vals, _) in cands.items():
        bank[slot] = (vals, emb[start : start + len(vals)])
        start += len(vals)
    _CACHE.append((model, params, style, bank))
    del _CACHE[:-_CACHE_SIZE]
    return bank


def choose(embeddings: np.ndarray, bank: dict, style: str) -> list[dict]:
    """The decoded slots (``slots`` of the module notes, ``scores`` included) of L2-normalised touch
    embeddings (B, D): each slot's nearest candidate, one product a slot for the whole batch."""
    picks = {}
    for slot, (vals, emb) in bank.items():
        sim = embeddings @ emb.T  # (B, candidates)
        best = np.argmax(sim, axis=1)
        picks[slot] = (vals, best, sim[np.arange(len(best)), best])
    if style != "words":  # every touch's region at once (one numpy call, not one a touch)
        (xs, x_best, _), (ys, y_best, _) = picks["pos_x"], picks["pos_y"]
        regions = labels.region_index(np.asarray(xs, np.float64)[x_best], np.asarray(ys, np.float64)[y_best])
    out = []
    for b in range(len(embeddings)):
        slots = dict(BASE)
        slots.update({slot: vals[best[b]] for slot, (vals, best, _) in picks.items()})
        if style == "words":
            r = labels.REGION_CLASSES.index(slots["position"])
            slots["pos_x"], slots["pos_y"] = (0.15, 0.5, 0.85)[r % 3], (0.15, 0.5, 0.85)[r // 3]
        else:
            slots["position"] = labels.REGION_CLASSES[int(regions[b])]
        slots["scores"] = {slot: float(score[b]) for slot, (_, _, score) in picks.items()}
        out.append(slots)
    return out


def decode(embedding: np.ndarray, bank: dict, style: str) -> tuple[str, dict]:
    """(sentence, slots) of one L2-normalised touch embedding (D,)."""
    (slots,) = choose(np.asarray(embedding)[None], bank, style)
    return sentence(slots, style), slots


def _checked(model, embeddings) -> np.ndarray:
    emb = normalize(np.asarray(embeddings, np.float32))
    if emb.ndim != 2 or emb.shape[1] != model.config.embed_dim:
        raise ValueError(f"touch embedding must be (D,) or (B, D) with D = {model.config.embed_dim}, got {np.shape(embeddings)}")
    if not np.all(np.isfinite(emb)):
        raise ValueError("touch embedding has non-finite values")
    return emb


def decode_slots(model, params, tokenizer, embeddings, style: str | None = None) -> list[dict]:
    """The decoded ``slots`` of each of ``embeddings`` (B, D), without rendering sentences: what scoring a
    whole split needs (``eval.describe_scores``), where the sentences would cost most of the time."""
    style = style or model.config.caption_style
    emb = _checked(model, embeddings)
    return choose(emb, _bank(model, params, tokenizer, style), style)


def describe_many(model, params, tokenizer, embeddings, style: str | None = None) -> list[tuple[str, dict]]:
    """``(sentence, slots)`` of each of ``embeddings`` (B, D) (normalised here), always a list."""
    style = style or model.config.caption_style
    return [(sentence(slots, style), slots) for slots in decode_slots(model, params, tokenizer, embeddings, style)]


def describe_touch(model, params, tokenizer, touch, style: str | None = None):
    """Describe one touch (or each of a batch) in ``style`` (default: the run's caption style)."""
    emb = embed_touches(model, params, touch) if isinstance(touch, dict) else np.atleast_2d(np.asarray(touch, np.float32))
    out = describe_many(model, params, tokenizer, emb, style)
    return out[0] if len(out) == 1 else out


__all__ = ["describe_touch", "describe_many", "decode_slots", "choose", "candidates", "slot_values", "decode", "record", "sentence", "BASE"]
