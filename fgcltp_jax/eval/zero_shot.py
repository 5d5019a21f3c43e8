"""Zero-shot classification from text prompts (no probe): the class whose prompt embedding is nearest.

For each task of ``data.labels.classes`` one prompt per class is written in the run's caption style
(``ModelConfig.caption_style``), embedded with ``FGCLTP.embed_text`` (jitted, once per call),
L2-normalised and compared (cosine) with the L2-normalised touch embeddings: the projected tactile
embedding ``__call__(batch)["tactile"]`` (the projected image embedding for ``image2d``, which has no
point tower). The prediction is the argmax over the task's prompts; only valid labels are scored.

Prompts (the clause of the base description's template that carries the class, in each style;
representative numeric values are the classes' bin centres, rounded to the token vocabulary):

========  ==========================================  ============================  ===========================
task      tokens                                      numbers                       words
========  ==========================================  ============================  ===========================
depth     "An object, pressed <depth_v>." v = 0.2,    "An object, pressed v mm."    "An object, pressed
          0.8, 1.7, 3.0 (light/shallow/moderate/deep)                               lightly/shallowly/..."
area      "An object with a <area_v> contact area."   "... with a 1 % contact       "An object with a
          v = 0.01, 0.04, 0.10, 0.30                  area." (v as percent)         tiny/small/... contact area."
position  "An object, pressed at <pos_x_u> <pos_y_v>."  "... pressed at (u, v)."     "... pressed at the upper
          u, v = centre of the 3 x 3 cell (0.15, 0.50, 0.85)                       left / the top / ..."
slide     "An object sliding towards <slide_a>."      "... sliding towards a        "An object sliding to the
          a = 0, 45, ..., 315                         degrees."                     right / upwards / ..."
twist     "An object twisting clockwise." / "An object twisting counter-clockwise." (every style)
shape     "A {shape word} object." (the deformation shape, ``language.SHAPE_WORDS``: "A point-like object.")
texture   "A {texture word} object." ("A smooth object.", "A knurled object."); "unknown": "An object."
object    "A {object word} object." (``language.OBJECT_WORDS``: "A spherical object.", "A U-shaped ...")
========  ==========================================  ============================  ===========================

``zero_shot(model, params, split, tokenizer, style=None)`` (``split``: a split's frozen features and
labels, ``eval.features.extract``'s dict, so the tower runs once for every evaluator) returns, per task, ``{"accuracy": float
(NaN when the split has no valid label of the task), "confusion": (C, C) int64 counts (row = true,
column = predicted), "classes": names, "count": valid samples}`` and ``"average"``: the mean accuracy
over the paper's tasks (``labels.PAPER_TASKS``: all but ``object``, whose words no caption carries)
with at least one valid sample.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from fgcltp_jax.data import labels, language
from fgcltp_jax.eval import bootstrap
from fgcltp_jax.objects import vocab
from fgcltp_jax.text import numeric_tokens
from fgcltp_jax.models.fgcltp import FGCLTP
from fgcltp_jax.shapes import pad_rows, padded_size

TASKS = ("depth", "area", "position", "slide", "twist", "shape", "texture", "object")
DEPTH_REPRESENTATIVE_MM = (0.2, 0.8, 1.7, 3.0)
AREA_REPRESENTATIVE = (0.01, 0.04, 0.10, 0.30)
POSITION_THIRDS = (0.15, 0.5, 0.85)
PROMPT_LENGTH = 32
FAIR_FORMS = 4
"""Sentence forms a class's prompts take in the fair zero-shot (``language.clause_sentences``)."""


def _tok(kind: str, v: float) -> str:
    return numeric_tokens.token(kind, v)


def _fmt(kind: str, v: float) -> str:
    return numeric_tokens.KINDS[kind].format(numeric_tokens.value(_tok(kind, v))[1])


SLOTS = ("depth", "area", "position", "axis", "slide")
"""The slots of a caption that carry one contact quantity (the numeric-token kinds)."""


def slot_prompt(slot: str, phrase: str) -> str:
    """The prompt of ``slot`` with ``phrase`` (a token, a printed value or words) in it: the clause of
    the base description that carries it (``language.clause_sentences``' first form)."""
    if slot not in SLOTS:
        raise ValueError(f"unknown slot {slot!r}; choose from {SLOTS}")
    return language.clause_sentences(slot, phrase)[0]


def numeric_phrase(slot: str, style: str, value) -> str:
    """How a caption of ``style`` (tokens or numbers) writes ``value`` in ``slot`` (position: (u, v)
    normalised; angles in degrees; depth in mm; area a face fraction), as ``data.language`` does."""
    if style not in ("tokens", "numbers"):
        raise ValueError(f"numeric_phrase: style 'tokens' or 'numbers', got {style!r}")
    write = _tok if style == "tokens" else _fmt
    if slot == "position":
        u, v = value
        return f"{_tok('pos_x', u)} {_tok('pos_y', v)}" if style == "tokens" else f"({_fmt('pos_x', u)}, {_fmt('pos_y', v)})"
    if slot == "area":
        return _tok("area", value) if style == "tokens" else f"{int(round(value * 100))} %"
    kind = {"depth": "depth", "axis": "principal", "slide": "slide"}[slot]
    text = write(kind, value)
    if style == "numbers":
        text += " mm" if slot == "depth" else " degrees"
    return f"towards {text}" if slot == "slide" else text


def word_phrases(slot: str) -> tuple[list[str], list]:
    """``(phrases, values)``: the word classes of ``slot`` as the words captions write them, and each
    class's representative value (position: the centre of its 3 x 3 cell)."""
    if slot == "depth":
        return [adv for _, _, adv in language.DEPTH_CUTS], list(DEPTH_REPRESENTATIVE_MM)
    if slot == "area":
        return [w for _, w in language.AREA_CUTS], list(AREA_REPRESENTATIVE)
    if slot == "position":
        return [f"the {w}" for w in language.REGION_WORDS], [(u, v) for v in POSITION_THIRDS for u in POSITION_THIRDS]
    if slot == "axis":
        return [f"the {w}" for w in language.AXIS_WORDS], [0.0, 45.0, 90.0, 135.0]
    if slot == "slide":
        return [language.SLIDE_PHRASES[w] for w in language.SLIDE_WORDS], [45.0 * k for k in range(8)]
    raise ValueError(f"unknown slot {slot!r}; choose from {SLOTS}")


def candidate_values(slot: str) -> list:
    """Every value a numeric caption can write in ``slot``: the kind's token grid (position: the
    (u, v) pairs; an axis has no sign, so below 180 degrees only)."""
    if slot == "position":
        grid = numeric_tokens.KINDS["pos_x"].values()
        return [(u, v) for v in numeric_tokens.KINDS["pos_y"].values() for u in grid]
    if slot == "axis":
        return [a for a in numeric_tokens.KINDS["principal"].values() if a < 180.0]
    if slot not in SLOTS:
        raise ValueError(f"unknown slot {slot!r}; choose from {SLOTS}")
    return list(numeric_tokens.KINDS[slot].values())


def candidates(slot: str, style: str) -> tuple[list[str], np.ndarray]:
    """``(prompts, values)``: one prompt per value the captions of ``style`` can write in ``slot``
    (every numeric token of the kind, the same grid printed as numbers, or each word class with its
    representative value); values (K,), position (K, 2)."""
    if style == "words":
        phrases, values = word_phrases(slot)
        return [slot_prompt(slot, p) for p in phrases], np.asarray(values, np.float64)
    values = candidate_values(slot)
    return [slot_prompt(slot, numeric_phrase(slot, style, v)) for v in values], np.asarray(values, np.float64)


def value_class(slot: str, values) -> np.ndarray:
    """The class (``labels.classes``' index) of each candidate value of ``slot`` (position: (K, 2))."""
    values = np.asarray(values, np.float64)
    if slot == "depth":
        return labels.bin_index(values, labels.DEPTH_CUTS_MM)
    if slot == "area":
        return labels.bin_index(values, labels.AREA_CUTS)
    if slot == "position":
        return np.asarray(labels.region_index(values[:, 0], values[:, 1]), np.int64)
    if slot == "slide":
        return labels.slide_sector(values)
    raise ValueError(f"slot {slot!r} is not a classification task")


def class_phrases(style: str, *, every_value: bool = False) -> dict[str, tuple[str, list[list[str]]]]:
    """Per task (``TASKS``), the clause slot of ``language.clause_sentences`` its prompts fill and, per
    class (``labels.classes``' order), the phrases the class is written with: its representative value
    alone, or with ``every_value`` (numeric captions) every value the captions can write inside the
    class's bin (every depth token from 0.5 to 1.1 mm for "shallow"); a bin no value falls in keeps
    its representative."""
    language.check_style(style)
    out: dict[str, tuple[str, list[list[str]]]] = {}
    if style == "words":
        for slot in ("depth", "area", "position", "slide"):
            out[slot] = (slot, [[phrase] for phrase in word_phrases(slot)[0]])
    else:
        _, centres = word_phrases("position")
        values = {"depth": DEPTH_REPRESENTATIVE_MM, "area": AREA_REPRESENTATIVE, "position": centres, "slide": [45.0 * k for k in range(8)]}
        for slot, vals in values.items():
            classes = [[numeric_phrase(slot, style, v)] for v in vals]
            if every_value:
                grid = candidate_values(slot)
                of = value_class(slot, grid)
                found = [[numeric_phrase(slot, style, v) for v, c in zip(grid, of) if c == k] for k in range(len(vals))]
                classes = [f or one for f, one in zip(found, classes)]
            out[slot] = (slot, classes)
    out["twist"] = ("twist", [[w] for w in labels.TWIST_CLASSES])
    noun = lambda word: language.with_article(f"{word} object") if word else "an object"  # noqa: E731
    out["shape"] = ("object", [[noun(language.SHAPE_WORDS[s])] for s in labels.SHAPE_CLASSES])
    out["object"] = ("object", [[noun(language.OBJECT_WORDS[s])] for s in vocab.SHAPE_CLASSES])
    out["texture"] = ("object", [[noun(language.TEXTURE_WORDS[t])] for t in vocab.TEXTURE_CLASSES])
    return {task: out[task] for task in TASKS}


def prompt_sets(style: str, forms: int = FAIR_FORMS) -> dict[str, list[list[str]]]:
    """Per task, the prompts of each class for the fair zero-shot: every phrase of ``class_phrases(style,
    every_value=True)`` in the first ``forms`` sentence forms of ``language.clause_sentences`` (the
    forms spread over the grammar's voices), so no class rests on one chosen value or one wording."""
    if isinstance(forms, bool) or not isinstance(forms, int) or forms < 1:
        raise ValueError(f"forms must be a positive int, got {forms!r}")
    return {task: [[s for p in phrases for s in language.clause_sentences(slot, p)[:forms]] for phrases in classes]
            for task, (slot, classes) in class_phrases(style, every_value=True).items()}


def prompts(style: str) -> dict[str, list[str]]:
    """Per task, one prompt per class (the order of ``labels.classes``' class names): the
    representative value in the base description's clause."""
    return {task: [language.clause_sentences(slot, phrases[0])[0] for phrases in classes]
            for task, (slot, classes) in class_phrases(style).items()}


@functools.lru_cache(maxsize=8)
def _text_fn(model: FGCLTP):
    return jax.jit(lambda params, ids, mask: model.apply({"params": params}, ids, mask, method=FGCLTP.embed_text))


def _touch(module: FGCLTP, batch: dict) -> jax.Array:
    return _project(module, module.encode(batch))


def _project(module: FGCLTP, features: jax.Array) -> jax.Array:
    head = module.proj_tactile if "tactile" in module.config.modalities else module.proj_image
    return head(features)


@functools.lru_cache(maxsize=8)
def _touch_fn(model: FGCLTP):
    return jax.jit(lambda params, batch: model.apply({"params": params}, batch, method=_touch))


@functools.lru_cache(maxsize=8)
def _project_fn(model: FGCLTP):
    return jax.jit(lambda params, features: model.apply({"params": params}, features, method=_project))


def normalize(x) -> np.ndarray:
    x = np.asarray(x, np.float32)
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)


def embed_texts(model: FGCLTP, params, tokenizer, texts, max_length: int = PROMPT_LENGTH, chunk: int = 128) -> np.ndarray:
    """L2-normalised text embeddings (N, D), in padded chunks of ``chunk``. The token axis is cut to the
    longest text's length rounded up to 8 (padding is masked, so the embeddings are the same): a
    few compiled shapes, and no attention spent on padding."""
    texts = list(texts)
    if not texts:
        return np.zeros((0, model.config.embed_dim), np.float32)
    max_length = min(max_length, model.config.text.max_position)
    tok = tokenizer.encode_batch(texts + [""] * (-len(texts) % chunk), max_length=max_length)
    ids, mask = np.asarray(tok["input_ids"]), np.asarray(tok["attention_mask"])
    length = min(max_length, -(-int(mask.sum(axis=1).max()) // 8) * 8)
    ids, mask = ids[:, :length], mask[:, :length]
    fn = _text_fn(model)
    out = [np.asarray(fn(params, jnp.asarray(ids[s : s + chunk]), jnp.asarray(mask[s : s + chunk]))) for s in range(0, len(ids), chunk)]
    return normalize(np.concatenate(out)[: len(texts)])


def embed_touches(model: FGCLTP, params, batch: dict) -> np.ndarray:
    """L2-normalised touch embeddings (B, D) of a loader batch (its ``points``, or ``image`` for image2d)."""
    key = "points" if "tactile" in model.config.modalities else "image"
    if key not in batch:
        raise ValueError(f"the batch has no {key!r} field (needed by the {model.config.variant} variant)")
    return normalize(_touch_fn(model)(params, {key: jnp.asarray(batch[key])}))


def touch_embeddings(model: FGCLTP, params, split: Mapping) -> np.ndarray:
    """L2-normalised touch embeddings (N, D) of a split's frozen features (``eval.features.extract``'s
    ``features`` (N, F)): the projection the contrastive loss compares with text, so the text
    evaluators read the features the probes read and run no tower again."""
    features = np.asarray(split["features"], np.float32)
    width = model.config.embed_dim
    if features.ndim != 2 or len(features) == 0:
        raise ValueError(f"touch_embeddings: features must be (N, F) with N >= 1, got {features.shape}")
    if not np.all(np.isfinite(features)):
        raise ValueError(f"touch_embeddings: {int((~np.isfinite(features)).any(axis=1).sum())} touches have non-finite features")
    out = normalize(_project_fn(model)(params, jnp.asarray(pad_rows(features, padded_size(len(features)))))[: len(features)])
    assert out.shape == (len(features), width), (out.shape, width)
    return out


def zero_shot(model: FGCLTP, params, split: Mapping, tokenizer, style: str | None = None, *, fair: bool = False,
              forms: int = FAIR_FORMS) -> dict:
    """Zero-shot accuracy and confusion per task on a split's frozen features and labels (``split``:
    ``eval.features.extract``'s dict; module notes). ``fair``: each class's text embedding is the mean
    over its ``prompt_sets(style, forms)`` (renormalised)."""
    style = style or model.config.caption_style
    sets = prompt_sets(style, forms) if fair else {t: [[p] for p in ps] for t, ps in prompts(style).items()}
    embedded = embed_texts(model, params, tokenizer, [p for t in TASKS for group in sets[t] for p in group])
    text, start = {}, 0
    for t in TASKS:
        sizes = [len(group) for group in sets[t]]
        text[t] = normalize(np.stack([embedded[start + a:start + a + n].mean(axis=0) for a, n in zip(np.cumsum([0, *sizes[:-1]]), sizes)]))
        start += sum(sizes)
    touch = touch_embeddings(model, params, split)
    truth = labels.classes({k: np.asarray(split[k]) for k in labels.LABEL_FIELDS})
    out: dict = {}
    accs = []
    for task in TASKS:
        y, valid, class_names = truth[task]
        assert len(class_names) == len(text[task]), task
        pred = np.argmax(touch @ text[task].T, axis=1)
        c = len(class_names)
        confusion = np.zeros((c, c), np.int64)
        np.add.at(confusion, (y[valid], pred[valid]), 1)
        n = int(valid.sum())
        acc = float(np.trace(confusion) / n) if n else float("nan")
        if n and task in labels.PAPER_TASKS:
            accs.append(acc)
        out[task] = {"accuracy": acc, "confusion": confusion, "classes": tuple(class_names), "count": n,
                     "prompts": [group if fair else group[0] for group in sets[task]]}
        if "touch" in split and n:  # right and scored frames per test touch, for the bootstrap of eval.bootstrap
            out[task]["by_touch"] = bootstrap.touch_counts(pred[valid] == y[valid], np.asarray(split["touch"])[valid])
    out["average"] = float(np.mean(accs)) if accs else float("nan")
    return out
