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

``zero_shot(model, params, loader, tokenizer, style=None)`` returns, per task, ``{"accuracy": float
(NaN when the split has no valid label of the task), "confusion": (C, C) int64 counts (row = true,
column = predicted), "classes": names, "count": valid samples}`` and ``"average"``: the mean accuracy
over the paper's tasks (``labels.PAPER_TASKS``: all but ``object``, whose words no caption carries)
with at least one valid sample.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from fgcltp_jax.data import labels, language
from fgcltp_jax.objects import vocab
from fgcltp_jax.text import numeric_tokens
from fgcltp_jax.models.fgcltp import FGCLTP

TASKS = ("depth", "area", "position", "slide", "twist", "shape", "texture", "object")
DEPTH_REPRESENTATIVE_MM = (0.2, 0.8, 1.7, 3.0)
AREA_REPRESENTATIVE = (0.01, 0.04, 0.10, 0.30)
POSITION_THIRDS = (0.15, 0.5, 0.85)
PROMPT_LENGTH = 32


def _tok(kind: str, v: float) -> str:
    return numeric_tokens.token(kind, v)


def _fmt(kind: str, v: float) -> str:
    return numeric_tokens.KINDS[kind].format(numeric_tokens.value(_tok(kind, v))[1])


SLOTS = ("depth", "area", "position", "axis", "slide")
"""The slots of a caption that carry one contact quantity (the numeric-token kinds)."""


def slot_prompt(slot: str, phrase: str) -> str:
    """The prompt of ``slot`` with ``phrase`` (a token, a printed value or words) in it: the clause of
    the base description that carries it."""
    if slot == "area":
        return f"An object with {language.article(phrase)} {phrase} contact area."
    templates = {"depth": "An object, pressed {}.", "position": "An object, pressed at {}.",
                 "axis": "An object, oriented along {}.", "slide": "An object sliding {}."}
    if slot not in templates:
        raise ValueError(f"unknown slot {slot!r}; choose from {SLOTS}")
    return templates[slot].format(phrase)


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


def candidates(slot: str, style: str) -> tuple[list[str], np.ndarray]:
    """``(prompts, values)``: one prompt per value the captions of ``style`` can write in ``slot``
    (every numeric token of the kind, the same grid printed as numbers, or each word class with its
    representative value); values (K,), position (K, 2)."""
    if style == "words":
        phrases, values = word_phrases(slot)
        return [slot_prompt(slot, p) for p in phrases], np.asarray(values, np.float64)
    if slot == "position":
        grid = numeric_tokens.KINDS["pos_x"].values()
        values = [(u, v) for v in numeric_tokens.KINDS["pos_y"].values() for u in grid]
    elif slot == "axis":
        values = [a for a in numeric_tokens.KINDS["principal"].values() if a < 180.0]  # an axis has no sign
    else:
        values = list(numeric_tokens.KINDS[slot].values())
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


def prompt_sets(style: str) -> dict[str, list[list[str]]]:
    """Per task, the prompts of each class for the fair zero-shot: with numeric text, one prompt per
    value the captions can write inside the class's bin (every depth token from 0.5 to 1.1 mm for
    "shallow"), so no class rests on one chosen value; with words, and for the tasks without a
    value, the class's one prompt."""
    out = {task: [[p] for p in ps] for task, ps in prompts(style).items()}
    if style == "words":
        return out
    for slot in ("depth", "area", "position", "slide"):
        texts, values = candidates(slot, style)
        of = value_class(slot, values)
        sets = [[t for t, c in zip(texts, of) if c == k] for k in range(len(out[slot]))]
        out[slot] = [found or single for found, single in zip(sets, out[slot])]  # a bin no value falls in keeps its prompt
    return out


def prompts(style: str) -> dict[str, list[str]]:
    """Per task, one prompt per class (the order of ``labels.classes``' class names)."""
    language.check_style(style)
    out: dict[str, list[str]] = {}
    if style == "words":
        for slot in ("depth", "area", "position", "slide"):
            out[slot] = [slot_prompt(slot, phrase) for phrase in word_phrases(slot)[0]]
    else:
        _, centres = word_phrases("position")
        values = {"depth": DEPTH_REPRESENTATIVE_MM, "area": AREA_REPRESENTATIVE, "position": centres, "slide": [45.0 * k for k in range(8)]}
        for slot, vals in values.items():
            out[slot] = [slot_prompt(slot, numeric_phrase(slot, style, v)) for v in vals]
    out["twist"] = [f"An object twisting {w}." for w in labels.TWIST_CLASSES]
    out["shape"] = [f"{language.upper_first(language.with_article(language.SHAPE_WORDS[s] + ' object'))}." for s in labels.SHAPE_CLASSES]
    out["object"] = [f"{language.upper_first(language.with_article(language.OBJECT_WORDS[s] + ' object'))}." for s in vocab.SHAPE_CLASSES]
    out["texture"] = [
        f"{language.upper_first(language.with_article(language.TEXTURE_WORDS[t] + ' object'))}." if language.TEXTURE_WORDS[t] else "An object."
        for t in vocab.TEXTURE_CLASSES
    ]
    return out


@functools.lru_cache(maxsize=8)
def _text_fn(model: FGCLTP):
    return jax.jit(lambda params, ids, mask: model.apply({"params": params}, ids, mask, method=FGCLTP.embed_text))


def _touch(module: FGCLTP, batch: dict) -> jax.Array:
    if "tactile" in module.config.modalities:
        return module.proj_tactile(module.point(batch["points"]).astype(jnp.float32))
    return module.proj_image(module.image(batch["image"]).astype(jnp.float32))


@functools.lru_cache(maxsize=8)
def _touch_fn(model: FGCLTP):
    return jax.jit(lambda params, batch: model.apply({"params": params}, batch, method=_touch))


def normalize(x) -> np.ndarray:
    x = np.asarray(x, np.float32)
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)


def embed_texts(model: FGCLTP, params, tokenizer, texts, max_length: int = PROMPT_LENGTH, chunk: int = 128) -> np.ndarray:
    """L2-normalised text embeddings (N, D), in padded chunks of ``chunk`` (one compiled shape)."""
    texts = list(texts)
    max_length = min(max_length, model.config.text.max_position)
    fn = _text_fn(model)
    out = []
    for s in range(0, len(texts), chunk):
        part = texts[s : s + chunk]
        tok = tokenizer.encode_batch(part + [""] * (chunk - len(part)), max_length=max_length)
        out.append(np.asarray(fn(params, jnp.asarray(tok["input_ids"]), jnp.asarray(tok["attention_mask"])))[: len(part)])
    return normalize(np.concatenate(out) if out else np.zeros((0, model.config.embed_dim), np.float32))


def embed_touches(model: FGCLTP, params, batch: dict) -> np.ndarray:
    """L2-normalised touch embeddings (B, D) of a loader batch (its ``points``, or ``image`` for image2d)."""
    key = "points" if "tactile" in model.config.modalities else "image"
    if key not in batch:
        raise ValueError(f"the batch has no {key!r} field (needed by the {model.config.variant} variant)")
    return normalize(_touch_fn(model)(params, {key: jnp.asarray(batch[key])}))


def zero_shot(model: FGCLTP, params, loader, tokenizer, style: str | None = None, *, fair: bool = False) -> dict:
    """Zero-shot accuracy and confusion per task over one pass of ``loader`` (module notes). ``fair``:
    each class's text embedding is the mean over its ``prompt_sets`` (renormalised)."""
    style = style or model.config.caption_style
    sets = prompt_sets(style) if fair else {t: [[p] for p in ps] for t, ps in prompts(style).items()}
    embedded = embed_texts(model, params, tokenizer, [p for t in TASKS for group in sets[t] for p in group])
    text, start = {}, 0
    for t in TASKS:
        sizes = [len(group) for group in sets[t]]
        text[t] = normalize(np.stack([embedded[start + a:start + a + n].mean(axis=0) for a, n in zip(np.cumsum([0, *sizes[:-1]]), sizes)]))
        start += sum(sizes)
    touch, fields = [], {k: [] for k in labels.LABEL_FIELDS}
    for batch in loader.epoch(0):
        touch.append(embed_touches(model, params, batch))
        for k in labels.LABEL_FIELDS:
            fields[k].append(np.asarray(batch[k]))
    touch = np.concatenate(touch)
    sample = {k: np.concatenate(v) for k, v in fields.items()}
    truth = labels.classes(sample)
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
    out["average"] = float(np.mean(accs)) if accs else float("nan")
    return out
