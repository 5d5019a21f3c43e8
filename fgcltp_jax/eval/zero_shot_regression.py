"""Reading contact quantities from text alone: zero-shot regression and text-to-touch retrieval, the
evaluations where only numeric text can win.

For each slot (``zero_shot.SLOTS``: depth, area, position, axis, slide) the candidates are one prompt
per value the variant's captions can write in that slot, inside the slot's fixed clause
(``zero_shot.slot_prompt``): every numeric token of the kind (``tokens``), the same grid printed as
numbers (``numbers``), or each word class with its representative value (``words``: a word variant
cannot say more than its bins).

* **Zero-shot regression.** A test touch's similarities to the candidates, times the model's learnt
  temperature, are a softmax over the values: its argmax is a point estimate, its expectation (a
  circular mean for angles) another. Errors are physical: mm of depth, percentage points of the face
  for area, % of the face for position (Euclidean, in normalised coordinates), degrees for the angles
  (circular: axis period 180, slide 360). Spearman's rho between the expectation and the truth for the
  linear slots (position: the mean of u's and v's); none for the angles.
* **Text-to-touch retrieval.** Each candidate prompt whose value lies inside the test split's range
  retrieves its ``k`` most similar test touches; the error is the physical distance of their true
  values from the query's, averaged over the touches and the queries. ``chance`` is the same for k
  touches drawn at random (the mean distance over all test touches): the floor a text embedding
  that knows nothing reaches.

Only touches in contact (``position_valid``) count, and for axis and slide only those with a valid
label. Given the frames' touch ids, a slot keeps per test touch the sums of its argmax and expectation
errors (``by_touch``; ``error_statistic`` rebuilds a mean error from them) for the touch bootstrap of a
paired difference (``eval.bootstrap``). ``score_slot`` is the pure scoring of one slot on given embeddings (tested on a planted
embedding); ``zero_shot_regression`` runs it on a split's frozen features; the candidates are ``zero_shot.candidates``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from scipy import stats

from fgcltp_jax.data import targets
from fgcltp_jax.eval import bootstrap, zero_shot
from fgcltp_jax.models.fgcltp import FGCLTP

PERIODS = {"axis": 180.0, "slide": 360.0}
UNITS = {"depth": "mm", "area": "% of the face", "position": "% of the face", "axis": "deg", "slide": "deg"}
SCALE = {"depth": 1.0, "area": 100.0, "position": 100.0, "axis": 1.0, "slide": 1.0}
TOP_K = 10
MAX_TEMPERATURE = 100.0  # CLIP's clamp of exp(logit_scale)


def distance(slot: str, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The physical distance of values ``a`` and ``b`` of ``slot`` (broadcast), in its unit."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if slot in PERIODS:
        period = PERIODS[slot]
        d = np.mod(a - b, period)
        return np.minimum(d, period - d)
    if slot == "position":
        return SCALE[slot] * np.linalg.norm(a - b, axis=-1)
    return SCALE[slot] * np.abs(a - b)


def _expectation(slot: str, probs: np.ndarray, values: np.ndarray) -> np.ndarray:
    if slot in PERIODS:
        angle = np.deg2rad(values) * (360.0 / PERIODS[slot])
        mean = np.arctan2(probs @ np.sin(angle), probs @ np.cos(angle))
        return np.mod(np.rad2deg(mean) * (PERIODS[slot] / 360.0), PERIODS[slot])
    return probs @ values


ESTIMATES = ("argmax", "expected")
"""The two point estimates of zero-shot regression, each with its error ``<estimate>_error``."""


def error_statistic(estimate: str) -> bootstrap.Statistic:
    """``statistic(slot, sums)``: the mean error of ``estimate`` (``ESTIMATES``) from a slot's per-touch sums."""
    if estimate not in ESTIMATES:
        raise ValueError(f"error_statistic: unknown estimate {estimate!r}; one of {ESTIMATES}")
    return lambda slot, sums: sums[estimate] / sums["count"]


def score_slot(slot: str, touch: np.ndarray, text: np.ndarray, values: np.ndarray, truth: np.ndarray, *,
               temperature: float, k: int = TOP_K, touch_ids: np.ndarray | None = None) -> dict:
    """Zero-shot regression and retrieval of one slot from L2-normalised ``touch`` (N, D) and ``text``
    (K, D) embeddings, the candidates' ``values`` (K,) or (K, 2) and the touches' ``truth``;
    ``touch_ids`` (N,): the frames' touch ids, to keep the per-touch error sums (``by_touch``)."""
    touch, text = np.asarray(touch, np.float64), np.asarray(text, np.float64)
    values, truth = np.asarray(values, np.float64), np.asarray(truth, np.float64)
    if touch.ndim != 2 or text.ndim != 2 or touch.shape[1] != text.shape[1] or len(values) != len(text) or len(truth) != len(touch):
        raise ValueError(f"score_slot({slot}): touch (N, D), text (K, D), values (K, ...) and truth (N, ...), got "
                         f"{touch.shape}, {text.shape}, {values.shape}, {truth.shape}")
    n = len(touch)
    if n == 0:
        return {"count": 0, "unit": UNITS[slot], "candidates": len(values)}
    sim = touch @ text.T
    logits = temperature * sim
    probs = np.exp(logits - logits.max(axis=1, keepdims=True))
    probs /= probs.sum(axis=1, keepdims=True)
    argmax = values[np.argmax(sim, axis=1)]
    expected = _expectation(slot, probs, values)
    errors = {"argmax": distance(slot, argmax, truth), "expected": distance(slot, expected, truth)}
    out = {"count": n, "unit": UNITS[slot], "candidates": len(values), **{f"{e}_error": float(errors[e].mean()) for e in ESTIMATES}}
    if touch_ids is not None:
        if np.shape(touch_ids) != (n,):
            raise ValueError(f"score_slot({slot}): touch_ids must be ({n},), got {np.shape(touch_ids)}")
        out["by_touch"] = bootstrap.touch_sums(touch_ids, **errors)
    if slot in PERIODS:
        out["spearman"] = None
    elif slot == "position":
        out["spearman"] = float(np.mean([stats.spearmanr(expected[:, j], truth[:, j]).statistic for j in range(2)]))
    else:
        out["spearman"] = float(stats.spearmanr(expected, truth).statistic)
    # retrieval: queries inside the truth's range (every angle is), the k nearest touches of each
    if slot in PERIODS:
        inside = np.ones(len(values), bool)
    else:
        low, high = truth.min(axis=0), truth.max(axis=0)
        inside = np.all((values >= low) & (values <= high), axis=-1) if values.ndim == 2 else (values >= low) & (values <= high)
    k = min(k, n)
    queries = np.flatnonzero(inside)
    if queries.size:
        top = np.argsort(-sim[:, queries].T, axis=1)[:, :k]  # (Q, k) touches
        found = distance(slot, truth[top], values[queries][:, None])
        chance = distance(slot, truth[None, :], values[queries][:, None])
        out.update({f"retrieval_error@{k}": float(found.mean()), "retrieval_chance": float(chance.mean()), "queries": int(queries.size)})
    return out


def truths(split: Mapping[str, np.ndarray], image_size: Sequence[int]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``{slot: (truth, valid)}`` from label fields (as loader batches and extracted features carry them)."""
    contact = np.asarray(split["position_valid"], bool)
    position = targets.position_fraction(split["position_px"], image_size)
    return {
        "depth": (np.asarray(split["depth"], np.float64), contact),
        "area": (np.asarray(split["area"], np.float64), contact),
        "position": (np.where(contact[:, None], position, 0.0), contact),
        "axis": (np.nan_to_num(np.asarray(split["axis_deg"], np.float64)), contact & np.asarray(split["axis_valid"], bool)),
        "slide": (np.nan_to_num(np.asarray(split["slide_deg"], np.float64)), contact & np.asarray(split["slide_valid"], bool)),
    }


def zero_shot_regression(model: FGCLTP, params, split: Mapping, tokenizer, image_size: Sequence[int], style: str | None = None, *,
                         k: int = TOP_K) -> dict:
    """Every slot's zero-shot regression and retrieval on a split's frozen features and labels (``split``:
    ``eval.features.extract``'s dict; ``image_size``: (H, W) of its tactile images; module notes)."""
    style = style or model.config.caption_style
    touch = zero_shot.touch_embeddings(model, params, split)
    temperature = float(min(np.exp(float(np.asarray(params["logit_scale"]))), MAX_TEMPERATURE))
    out: dict = {"style": style, "temperature": temperature}
    for slot, (truth, valid) in truths(split, image_size).items():
        prompts, values = zero_shot.candidates(slot, style)
        text = zero_shot.embed_texts(model, params, tokenizer, prompts)
        ids = np.asarray(split["touch"])[valid] if "touch" in split else None
        out[slot] = score_slot(slot, touch[valid], text, values, truth[valid], temperature=temperature, k=k, touch_ids=ids)
    return out
