"""Objectives of FG-CLTP (paper IV-C "Contrastive Language Tactile Pretraining", IV-D "Auxiliary
Physical Regression"), as pure ``jnp`` functions.

* :func:`contrastive_loss`: CLIP InfoNCE between two modalities, both directions.
* :func:`tri_modal_loss`: ``L_Align = sum_pairs lambda_ab / 2 * (L_a->b + L_b->a)`` over the configured
  modality pairs (tactile-text, tactile-image, text-image), with per-pair metrics.
* :func:`regression_loss`: masked MSE of the auxiliary physical-regression head.
* :func:`total_loss`: ``L_Total = L_Align + w * L_Regre`` (the paper uses ``w = 1``).
* :func:`magnitude_order_loss`: an optional regulariser on the numeric-token table (off by default;
  not part of the paper).

Normalisation: the paper writes ``L_T->L = -1/2 sum_i log softmax_ii``; here each direction is the
MEAN over the batch of ``-log softmax_ii`` (CLIP's convention, independent of batch size), and the
1/2 appears once, in the symmetric combination of the two directions.

Temperature: ``logit_scale`` is the learnable ``log(1/tau)`` (CLIP init ``log(1/0.07)``); logits are
``exp(logit_scale) * a_hat @ b_hat.T``. The losses use the value they are given; the training step
should clamp the PARAMETER after each update with :func:`clamp_logit_scale` (CLIP / open_clip
practice; clamping inside the forward pass would zero its gradient once it hits the bound).
"""

from __future__ import annotations

import math
from typing import Mapping

import jax
import jax.numpy as jnp

from fgcltp_jax.models.fgcltp import LOGIT_SCALE_INIT  # re-exported: the model owns its initial value
from fgcltp_jax.text import numeric_tokens

LOGIT_SCALE_MAX = math.log(100.0)

_NEG_INF = -jnp.inf


def clamp_logit_scale(x):
    """``x`` clipped to ``[0, log(100)]`` (temperature between 0.01 and 1), as CLIP does."""
    return jnp.clip(x, 0.0, LOGIT_SCALE_MAX)


def _l2_normalize(x: jax.Array) -> jax.Array:
    x = jnp.asarray(x).astype(jnp.float32)
    return x / jnp.maximum(jnp.linalg.norm(x, axis=-1, keepdims=True), 1e-12)


def same_text_matrix(caption_ids: jax.Array) -> jax.Array:
    """(B, B) bool, True where samples ``i`` and ``j`` carry the same caption (hash/id equality);
    the diagonal is always True."""
    ids = jnp.asarray(caption_ids)
    return ids[:, None] == ids[None, :]


def _logits(a: jax.Array, b: jax.Array, logit_scale) -> jax.Array:
    scale = jnp.exp(jnp.asarray(logit_scale, jnp.float32))
    return scale * (_l2_normalize(a) @ _l2_normalize(b).T)


def _duplicate_mask(same_text: jax.Array | None, n: int) -> jax.Array | None:
    """True on the OFF-diagonal same-text pairs (those removed from the softmax denominator)."""
    if same_text is None:
        return None
    same = jnp.asarray(same_text, bool)
    if same.shape != (n, n):
        raise ValueError(f"same_text has shape {same.shape}, expected ({n}, {n})")
    return same & ~jnp.eye(n, dtype=bool)


def _infonce_rows(logits: jax.Array, drop: jax.Array | None) -> jax.Array:
    """Mean over rows of ``-log softmax(logits_i)[i]`` with ``drop`` entries excluded (logit -> -inf).
    The diagonal is never dropped, so every row's logsumexp is finite."""
    if drop is not None:
        logits = jnp.where(drop, _NEG_INF, logits)
    lse = jax.nn.logsumexp(logits, axis=-1)
    return jnp.mean(lse - jnp.diagonal(logits))


def contrastive_loss(a: jax.Array, b: jax.Array, logit_scale, *, same_text: jax.Array | None = None):
    """CLIP InfoNCE between ``a`` (B, D) and ``b`` (B, D): ``(loss_a_to_b, loss_b_to_a)``.

    Both inputs are upcast to float32 and L2-normalised; ``logits = exp(logit_scale) * a @ b.T``;
    ``loss_a_to_b = mean_i [logsumexp_j logits_ij - logits_ii]`` (row-wise), ``loss_b_to_a`` the same
    on ``logits.T``.

    Duplicate captions: templated captions repeat inside a batch, and a sample whose caption is
    identical to sample ``i``'s is not a negative of ``i``. With ``same_text`` ((B, B) bool, True where
    samples ``i`` and ``j`` have the same caption, diagonal True) the OFF-diagonal same-text pairs are
    MASKED OUT of the softmax denominator (their logit set to -inf) in both directions, so they are
    neither pushed apart nor counted as extra positives. We mask rather than use soft targets
    (spreading the target mass over all duplicates): masking keeps each row a plain one-positive
    InfoNCE whose positive is the paired sample, and the loss with no duplicates is exactly CLIP's.
    """
    a = jnp.asarray(a)
    b = jnp.asarray(b)
    if a.ndim != 2 or a.shape != b.shape:
        raise ValueError(f"expected two (B, D) arrays of the same shape, got {a.shape} and {b.shape}")
    logits = _logits(a, b, logit_scale)
    drop = _duplicate_mask(same_text, a.shape[0])
    loss_ab = _infonce_rows(logits, drop)
    loss_ba = _infonce_rows(logits.T, None if drop is None else drop.T)
    return loss_ab, loss_ba


def retrieval_accuracy(a: jax.Array, b: jax.Array, *, same_text: jax.Array | None = None) -> jax.Array:
    """Top-1 retrieval accuracy a -> b: fraction of rows ``i`` whose most similar ``b_j`` is ``b_i``
    or, with ``same_text``, any ``b_j`` with the same caption as ``i`` (unmasked similarities)."""
    sims = _l2_normalize(a) @ _l2_normalize(b).T
    best = jnp.argmax(sims, axis=-1)
    n = sims.shape[0]
    if same_text is None:
        hit = best == jnp.arange(n)
    else:
        hit = jnp.asarray(same_text, bool)[jnp.arange(n), best]
    return jnp.mean(hit.astype(jnp.float32))


DEFAULT_PAIR_WEIGHTS: dict[tuple[str, str], float] = {
    ("tactile", "text"): 1.0,
    ("tactile", "image"): 1.0,
    ("text", "image"): 1.0,
}


def tri_modal_loss(
    embeddings: Mapping[str, jax.Array],
    logit_scale,
    *,
    weights: Mapping[tuple[str, str], float],
    same_text: jax.Array | None = None,
    text_key: str = "text",
):
    """``L_Align = sum_{(a, b) in weights} lambda_ab / 2 * (L_a->b + L_b->a)`` and metrics.

    ``embeddings`` maps modality name -> (B, D) features (rows are the same samples in every
    modality); ``weights`` maps modality pairs, e.g. ``("tactile", "text")``, to ``lambda``. One shared
    ``logit_scale`` (the paper's single learnable tau).

    ``same_text`` (see :func:`contrastive_loss`) is applied ONLY to pairs that involve ``text_key``:
    two samples with identical captions are indistinguishable on the text side, but their touches
    (and rendered images) are still different, so for e.g. (tactile, image) the other sample remains a
    true negative and nothing is masked.

    Metrics (all float32 scalars): ``loss/{a}_{b}`` = ``(L_a->b + L_b->a) / 2`` (unweighted),
    ``loss/{a}_to_{b}``, ``loss/{b}_to_{a}``, ``acc/{a}_to_{b}``, ``acc/{b}_to_{a}`` (top-1 retrieval;
    for text pairs a hit is any same-text partner), ``loss/align``, ``logit_scale`` and
    ``temperature`` (= ``exp(-logit_scale)``).
    """
    total = jnp.zeros((), jnp.float32)
    metrics: dict[str, jax.Array] = {}
    for (ka, kb), lam in weights.items():
        for k in (ka, kb):
            if k not in embeddings:
                raise KeyError(f"pair ({ka!r}, {kb!r}) needs embeddings[{k!r}]; have {sorted(embeddings)}")
        mask = same_text if text_key in (ka, kb) else None
        l_ab, l_ba = contrastive_loss(embeddings[ka], embeddings[kb], logit_scale, same_text=mask)
        pair = 0.5 * (l_ab + l_ba)
        total = total + lam * pair
        metrics[f"loss/{ka}_{kb}"] = pair
        metrics[f"loss/{ka}_to_{kb}"] = l_ab
        metrics[f"loss/{kb}_to_{ka}"] = l_ba
        metrics[f"acc/{ka}_to_{kb}"] = retrieval_accuracy(embeddings[ka], embeddings[kb], same_text=mask)
        metrics[f"acc/{kb}_to_{ka}"] = retrieval_accuracy(
            embeddings[kb], embeddings[ka], same_text=None if mask is None else jnp.asarray(mask, bool).T
        )
    scale = jnp.asarray(logit_scale, jnp.float32)
    metrics["loss/align"] = total
    metrics["logit_scale"] = scale
    metrics["temperature"] = jnp.exp(-scale)
    return total, metrics


def regression_loss(pred: jax.Array, target: jax.Array, valid: jax.Array) -> jax.Array:
    """MSE over the VALID entries of (B, K) predictions/targets (paper IV-D, ``1/V sum_c |y_hat - y|^2``
    averaged over the batch; with missing labels, the mean is over the valid (sample, channel)
    entries). Invalid targets (even NaN) are ignored, in value and gradient; an all-invalid batch
    gives 0."""
    pred = jnp.asarray(pred).astype(jnp.float32)
    valid = jnp.asarray(valid, bool)
    target = jnp.where(valid, jnp.asarray(target).astype(jnp.float32), 0.0)
    diff = jnp.where(valid, pred - target, 0.0)
    count = jnp.sum(valid.astype(jnp.float32))
    return jnp.sum(diff * diff) / jnp.maximum(count, 1.0)


def total_loss(align, regression, regression_weight=1.0):
    """``L_Total = L_Align + regression_weight * L_Regre`` (paper: weight 1)."""
    return align + regression_weight * regression


def magnitude_order_loss(numeric_table: jax.Array, margin: float = 0.0) -> jax.Array:
    """Optional regulariser: within each numeric kind (its rows are consecutive, ascending, in
    ``numeric_tokens.all_tokens()`` order), neighbours should be more similar than next-neighbours:
    mean over triplets of ``relu(margin + cos(e_i, e_{i+2}) - cos(e_i, e_{i+1}))`` (angle kinds wrap
    around). Each kind's triplets are averaged, then the kinds. Off unless the training loop adds it
    (``magnitude_order_weight > 0``).
    """
    table = jnp.asarray(numeric_table, jnp.float32)
    unit = table / jnp.maximum(jnp.linalg.norm(table, axis=-1, keepdims=True), 1e-8)
    losses, start = [], 0
    for kind in numeric_tokens.KINDS.values():
        n = kind.count
        e = unit[start : start + n]
        start += n
        if kind.circular:
            e1, e2 = jnp.roll(e, -1, axis=0), jnp.roll(e, -2, axis=0)
        else:
            if n < 3:
                continue
            e, e1, e2 = e[:-2], e[1:-1], e[2:]
        near = jnp.sum(e * e1, axis=-1)
        far = jnp.sum(e * e2, axis=-1)
        losses.append(jnp.mean(jax.nn.relu(margin + far - near)))
    if start != table.shape[0]:
        raise ValueError(f"numeric table has {table.shape[0]} rows, numeric_tokens has {start}")
    return jnp.mean(jnp.stack(losses))


__all__ = [
    "magnitude_order_loss",
    "LOGIT_SCALE_INIT",
    "LOGIT_SCALE_MAX",
    "DEFAULT_PAIR_WEIGHTS",
    "clamp_logit_scale",
    "same_text_matrix",
    "contrastive_loss",
    "retrieval_accuracy",
    "tri_modal_loss",
    "regression_loss",
    "total_loss",
]
