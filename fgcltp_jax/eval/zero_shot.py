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
shape     "A {shape word} object." (``language.SHAPE_WORDS``: "A spherical object.", "A U-shaped ...")
texture   "A {texture word} object." ("A smooth object.", "A knurled object."); "unknown": "An object."
========  ==========================================  ============================  ===========================

``zero_shot(model, params, loader, tokenizer, style=None)`` returns, per task, ``{"accuracy": float
(NaN when the split has no valid label of the task), "confusion": (C, C) int64 counts (row = true,
column = predicted), "classes": names, "count": valid samples}`` and ``"average"``: the mean accuracy
over the tasks with at least one valid sample.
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

TASKS = ("depth", "area", "position", "slide", "twist", "shape", "texture")
DEPTH_REPRESENTATIVE_MM = (0.2, 0.8, 1.7, 3.0)
AREA_REPRESENTATIVE = (0.01, 0.04, 0.10, 0.30)
POSITION_THIRDS = (0.15, 0.5, 0.85)
PROMPT_LENGTH = 32


def _tok(kind: str, v: float) -> str:
    return numeric_tokens.token(kind, v)


def _fmt(kind: str, v: float) -> str:
    return numeric_tokens.KINDS[kind].format(numeric_tokens.value(_tok(kind, v))[1])


def _with_area(a: str) -> str:
    return f"An object with {language.article(a)} {a} contact area."


def prompts(style: str) -> dict[str, list[str]]:
    """Per task, one prompt per class (the order of ``labels.classes``' class names)."""
    language.check_style(style)
    out: dict[str, list[str]] = {}
    if style == "tokens":
        out["depth"] = [f"An object, pressed {_tok('depth', v)}." for v in DEPTH_REPRESENTATIVE_MM]
        out["area"] = [_with_area(_tok("area", v)) for v in AREA_REPRESENTATIVE]
        out["position"] = [f"An object, pressed at {_tok('pos_x', u)} {_tok('pos_y', v)}." for v in POSITION_THIRDS for u in POSITION_THIRDS]
        out["slide"] = [f"An object sliding towards {_tok('slide', 45.0 * k)}." for k in range(8)]
    elif style == "numbers":
        out["depth"] = [f"An object, pressed {_fmt('depth', v)} mm." for v in DEPTH_REPRESENTATIVE_MM]
        out["area"] = [_with_area(f"{int(round(v * 100))} %") for v in AREA_REPRESENTATIVE]
        out["position"] = [f"An object, pressed at ({_fmt('pos_x', u)}, {_fmt('pos_y', v)})." for v in POSITION_THIRDS for u in POSITION_THIRDS]
        out["slide"] = [f"An object sliding towards {_fmt('slide', 45.0 * k)} degrees." for k in range(8)]
    else:
        out["depth"] = [f"An object, pressed {adv}." for _, _, adv in language.DEPTH_CUTS]
        out["area"] = [_with_area(w) for _, w in language.AREA_CUTS]
        out["position"] = [f"An object, pressed at the {w}." for w in language.REGION_WORDS]
        out["slide"] = [f"An object sliding {language.SLIDE_PHRASES[w]}." for w in language.SLIDE_WORDS]
    out["twist"] = [f"An object twisting {w}." for w in labels.TWIST_CLASSES]
    out["shape"] = [f"{language.upper_first(language.with_article(language.SHAPE_WORDS[s] + ' object'))}." for s in vocab.SHAPE_CLASSES]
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


def zero_shot(model: FGCLTP, params, loader, tokenizer, style: str | None = None) -> dict:
    """Zero-shot accuracy and confusion per task over one pass of ``loader`` (module notes)."""
    style = style or model.config.caption_style
    table = prompts(style)
    names = [t for t in TASKS for _ in table[t]]
    text = embed_texts(model, params, tokenizer, [p for t in TASKS for p in table[t]])
    touch, fields = [], {k: [] for k in labels.LABEL_FIELDS}
    for batch in loader.epoch(0):
        touch.append(embed_touches(model, params, batch))
        for k in labels.LABEL_FIELDS:
            fields[k].append(np.asarray(batch[k]))
    touch = np.concatenate(touch)
    sample = {k: np.concatenate(v) for k, v in fields.items()}
    truth = labels.classes(sample)
    names = np.asarray(names)
    out: dict = {}
    accs = []
    for task in TASKS:
        y, valid, class_names = truth[task]
        assert len(class_names) == len(table[task]), task
        sim = touch @ text[names == task].T
        pred = np.argmax(sim, axis=1)
        c = len(class_names)
        confusion = np.zeros((c, c), np.int64)
        np.add.at(confusion, (y[valid], pred[valid]), 1)
        n = int(valid.sum())
        acc = float(np.trace(confusion) / n) if n else float("nan")
        if n:
            accs.append(acc)
        out[task] = {"accuracy": acc, "confusion": confusion, "classes": tuple(class_names), "count": n, "prompts": list(table[task])}
    out["average"] = float(np.mean(accs)) if accs else float("nan")
    return out
