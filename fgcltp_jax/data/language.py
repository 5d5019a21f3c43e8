"""Contact-state descriptions (paper III-B "Language Labeling", IV-B "Discrete Numeric Tokenization").

One sample's labels (``data.labels``; the record ``generate.fields`` stores) become a sentence on the
paper's template

    "A [texture] [shape] object, pressed [depth] at [position] with a [area] contact area, oriented
    along [axis], sliding towards [orientation] and twisting [clockwise]."

in three styles that carry the same content at two resolutions:

* ``"tokens"`` (FG-CLTP): every number is one numeric token of ``text.numeric_tokens``
  (``<depth_2.1>``, ``<area_0.21>``, ``<pos_x_0.45> <pos_y_0.60>``, ``<principal_90>``, ``<slide_135>``).
* ``"numbers"`` (the paper's "w/o token" ablation): the *same bin values* written as plain numbers
  ("2.1 mm", "21 %", "(0.45, 0.60)", "90 degrees", "towards 135 degrees"), so tokens and numbers
  carry identical information.
* ``"words"`` (the CLTP baseline): qualitative words only (no digit, no ``<``). Every word except the
  position is a function of the numeric token's *bin value*, so words are an exact coarsening of the
  tokens; the position word is the label's own 3 x 3 ``position_region``.

Cut points of the words style (one table; bins are the numeric tokens' bin values):

=========== ============================== =================================================================
clause      tokens / numbers               words
=========== ============================== =================================================================
depth       ``<depth_2.1>`` / "2.1 mm"     "lightly" < 0.5 mm <= "shallowly" < 1.2 mm <= "moderately" < 2.2 mm
                                           <= "deeply" (categories light / shallow / moderate / deep)
area        ``<area_0.21>`` / "21 %"       "tiny" < 0.02 <= "small" < 0.06 <= "medium" < 0.15 <= "large"
                                           (fraction of the sensor face; about the quartiles of the
                                           default generator's contacts, median 0.04, 90 % below 0.21)
position    ``<pos_x_u/W> <pos_y_v/H>`` /  ``position_region`` 0-8, row-major from the image's upper left:
            "(u/W, v/H)"                   "the upper left", "the top", "the upper right", "the left",
                                           "the centre", "the right", "the lower left", "the bottom",
                                           "the lower right" (thirds of the image; ``data.labels``)
axis        ``<principal_90>`` /           45-degree sectors centred on 0 / 45 / 90 / 135 (axis mod 180):
            "90 degrees"                   "the horizontal" [157.5, 180) u [0, 22.5), "the rising diagonal"
                                           [22.5, 67.5), "the vertical" [67.5, 112.5), "the falling
                                           diagonal" [112.5, 157.5)
slide       ``towards <slide_135>`` /      8 sectors of 45 degrees centred on 0, 45, ..., 315 (sensor frame,
            "towards 135 degrees"          0 = +x = image right, 90 = +y = image up): "to the right",
                                           "to the upper right", "upwards", "to the upper left", "to the
                                           left", "to the lower left", "downwards", "to the lower right"
twist       "clockwise" / "counter-clockwise" in every style (``twist_sign`` -1 / +1)
=========== ============================== =================================================================

The depth cuts leave "deeply" to the deepest ~8 % of the default generator's presses (median 0.8 mm).
Angle bins are multiples of 5 degrees, so no bin straddles a sector edge (22.5 + 45 k): the words of a
bin value and of the raw angle agree. Principal axes are binned on [0, 180): an axis of 178 degrees
rounds to 180, which is the axis ``<principal_0>`` (never ``<principal_180>``).

Other rules:

* Shape / texture: the paper's "[texture] [shape]" words. The shape is the deformation shape of the
  contact patch (``labels.SHAPE_CLASSES``; paper III-B: the shape seen in the contact depth map, not
  the object's category), in ``SHAPE_WORDS``: "point-like", "round", "elliptical", "line-like",
  "ring-shaped", "multi-contact", "irregular" ("A smooth ring-shaped object, pressed ..."); it is
  left out when ``shape_valid`` is False (no contact). The texture word (``TEXTURE_WORDS``) is left
  out when the texture is "unknown" or ``texture_valid`` is False ("smooth" stays). The object's own
  class (``object_class``) is in no caption, as in the paper's template; ``OBJECT_WORDS`` names its
  classes for the zero-shot prompts of the ``object`` task ("u_cylinder" -> "U-shaped cylindrical").
* An invalid label drops its clause (axis, slide, twist); the list is re-punctuated for every subset
  ("..., oriented along X, sliding Y and twisting Z"). Without contact (``position_valid`` False) the
  description is the short "A ... object, not in contact with the sensor." and names no motion.
* Paraphrases (the paper made ten per description with an LLM): a deterministic, seedable grammar of
  clause orders, synonyms, voices (fragment, passive, object / sensor / gel as subject) and one- vs
  two- or three-sentence forms. Paraphrase 0 is the base description; every paraphrase keeps every
  content unit (``content_units``) of the base exactly. The grammar's choices do not depend on the
  style, so paraphrase k of one record is the same sentence in all three styles, only the values
  differ (tokens <-> numbers <-> words).

Phrases for sentences built elsewhere on the same words (the zero-shot prompts, ``eval.zero_shot``):
``check_style``, ``article`` / ``with_article`` ("an irregular object"), ``upper_first`` and the word
tables (``DEPTH_CUTS``, ``AREA_CUTS``, ``REGION_WORDS``, ``SLIDE_WORDS`` / ``SLIDE_PHRASES``,
``SHAPE_WORDS``, ``OBJECT_WORDS``, ``TEXTURE_WORDS``). A record's fields are ``labels.LABEL_FIELDS``.
"""

from __future__ import annotations

import dataclasses
import math
import random
import re
from collections import Counter
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from fgcltp_jax.data import labels
from fgcltp_jax.objects import vocab
from fgcltp_jax.text import numeric_tokens

STYLES: tuple[str, ...] = ("tokens", "numbers", "words")

# --------------------------------------------------------------------------------------- vocabularies

# (exclusive upper bound, category, adverb) on the bin value.
# The cut points and class names are the label module's (``labels.DEPTH_CUTS_MM``, ``labels.AREA_CUTS``).
DEPTH_CUTS: tuple[tuple[float, str, str], ...] = tuple(
    zip((*labels.DEPTH_CUTS_MM, math.inf), labels.DEPTH_CLASSES, ("lightly", "shallowly", "moderately", "deeply"))
)
AREA_CUTS: tuple[tuple[float, str], ...] = tuple(zip((*labels.AREA_CUTS, math.inf), labels.AREA_CLASSES))
REGION_WORDS: tuple[str, ...] = labels.REGION_CLASSES
AXIS_WORDS: tuple[str, ...] = ("horizontal", "rising diagonal", "vertical", "falling diagonal")  # centred on 0, 45, 90, 135
SLIDE_WORDS: tuple[str, ...] = ("right", "upper right", "up", "upper left", "left", "lower left", "down", "lower right")
SLIDE_PHRASES: dict[str, str] = {w: ("upwards" if w == "up" else "downwards" if w == "down" else f"to the {w}") for w in SLIDE_WORDS}
TWIST_WORDS: dict[int, str] = {1: "counter-clockwise", -1: "clockwise"}

SHAPE_WORDS: dict[str, str] = {
    "point": "point-like", "round": "round", "ellipse": "elliptical", "line": "line-like",
    "ring": "ring-shaped", "multi-region": "multi-contact", "irregular": "irregular",
}
OBJECT_WORDS: dict[str, str] = {
    "sphere": "spherical", "cylinder": "cylindrical", "capsule": "capsule-shaped", "box": "box-shaped",
    "cone": "conical", "torus": "toroidal", "ellipsoid": "ellipsoidal", "cross": "cross-shaped",
    "star": "star-shaped", "hexagon": "hexagonal", "triangle": "triangular", "square": "square",
    "u_cylinder": "U-shaped cylindrical", "groove": "slotted", "ring": "ring-shaped", "nut": "nut",
    "bolt": "bolt", "washer": "washer", "gear": "gear", "peg": "peg", "pin": "pin", "key": "key",
    "bearing": "bearing", "household": "household", "irregular": "irregular",
}
TEXTURE_WORDS: dict[str, str | None] = {
    "smooth": "smooth", "ribbed": "ribbed", "grooved": "grooved", "knurled": "knurled", "dotted": "dotted",
    "threaded": "threaded", "rough": "rough", "unknown": None,
}
assert set(SHAPE_WORDS) == set(labels.SHAPE_CLASSES) and set(OBJECT_WORDS) == set(vocab.SHAPE_CLASSES)
assert set(TEXTURE_WORDS) == set(vocab.TEXTURE_CLASSES)



def depth_category(depth_bin: float) -> str:
    """light / shallow / moderate / deep of a depth bin value (mm)."""
    return next(c for cut, c, _ in DEPTH_CUTS if depth_bin < cut)


def area_word(area_bin: float) -> str:
    return next(w for cut, w in AREA_CUTS if area_bin < cut)


def axis_word(axis_bin: float) -> str:
    return AXIS_WORDS[int(math.floor(((axis_bin % 180.0) + 22.5) / 45.0)) % 4]


def slide_word(slide_bin: float) -> str:
    return SLIDE_WORDS[int(math.floor(((slide_bin % 360.0) + 22.5) / 45.0)) % 8]


# ------------------------------------------------------------------------------------------- record


def _scalar(name: str, value: Any) -> np.ndarray:
    arr = np.asarray(value)
    if arr.ndim != 0:
        raise ValueError(f"label record: field {name!r} must be a scalar, got shape {arr.shape}")
    return arr


def _as_float(name: str, value: Any) -> float:
    arr = _scalar(name, value)
    if arr.dtype.kind not in "fiu":
        raise ValueError(f"label record: field {name!r} must be a number, got {value!r}")
    return float(arr)


def _as_int(name: str, value: Any) -> int:
    arr = _scalar(name, value)
    if arr.dtype.kind not in "iu":
        raise ValueError(f"label record: field {name!r} must be an integer, got {value!r}")
    return int(arr)


def _as_bool(name: str, value: Any) -> bool:
    arr = _scalar(name, value)
    if arr.dtype.kind == "b":
        return bool(arr)
    if arr.dtype.kind in "iu" and int(arr) in (0, 1):
        return bool(int(arr))
    raise ValueError(f"label record: flag {name!r} must be a bool, got {value!r}")


@dataclasses.dataclass(frozen=True)
class LabelRecord:
    """The labels one description is built from (``data.labels`` conventions; values of invalid
    labels are ignored and may be NaN). Construction checks and normalises every field to a plain
    Python value; ``from_sample`` builds one from a ``Dataset`` sample (or any mapping)."""

    depth: float
    area: float
    position_px: tuple[float, float]
    position_valid: bool
    position_region: int
    axis_deg: float
    axis_valid: bool
    slide_deg: float
    slide_valid: bool
    twist_sign: int
    twist_valid: bool
    shape: int
    shape_valid: bool
    object_class: int
    texture: int
    texture_valid: bool
    # One field per label of ``labels.LABEL_FIELDS`` (checked below the class).

    def __post_init__(self):
        put = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731
        for k in ("depth", "area", "axis_deg", "slide_deg"):
            put(k, _as_float(k, getattr(self, k)))
        for k in ("position_region", "twist_sign", "shape", "object_class", "texture"):
            put(k, _as_int(k, getattr(self, k)))
        for k in ("position_valid", "axis_valid", "slide_valid", "twist_valid", "shape_valid", "texture_valid"):
            put(k, _as_bool(k, getattr(self, k)))
        pos = np.asarray(self.position_px)
        if pos.shape != (2,) or pos.dtype.kind not in "fiu":
            raise ValueError(f"label record: field 'position_px' must be 2 numbers (u, v), got {self.position_px!r}")
        put("position_px", (float(pos[0]), float(pos[1])))

        for k in ("depth", "area"):  # always computed: no flag
            if not math.isfinite(getattr(self, k)):
                raise ValueError(f"label record: field {k!r} is {getattr(self, k)} (it has no valid flag and must be finite)")
        if self.depth < 0:
            raise ValueError(f"label record: depth {self.depth} mm is negative")
        if not 0.0 <= self.area <= 1.0:
            raise ValueError(f"label record: area {self.area} is not a fraction in [0, 1]")
        checks = (
            ("position_px", self.position_valid, "position_valid", all(math.isfinite(x) for x in self.position_px)),
            ("axis_deg", self.axis_valid, "axis_valid", math.isfinite(self.axis_deg)),
            ("slide_deg", self.slide_valid, "slide_valid", math.isfinite(self.slide_deg)),
        )
        for field, valid, flag, finite in checks:
            if valid and not finite:
                raise ValueError(f"label record: field {field!r} is {getattr(self, field)} but {flag} is True")
        if self.position_valid and not 0 <= self.position_region < len(REGION_WORDS):
            raise ValueError(f"label record: position_region {self.position_region} is not in 0-8 but position_valid is True")
        if self.twist_valid and self.twist_sign not in TWIST_WORDS:
            raise ValueError(f"label record: twist_sign {self.twist_sign} is not +1 or -1 but twist_valid is True")
        if self.shape_valid and not 0 <= self.shape < len(labels.SHAPE_CLASSES):
            raise ValueError(f"label record: shape {self.shape} is not an index into labels.SHAPE_CLASSES but shape_valid is True")
        if not 0 <= self.object_class < len(vocab.SHAPE_CLASSES):
            raise ValueError(f"label record: object_class {self.object_class} is not an index into vocab.SHAPE_CLASSES")
        if not 0 <= self.texture < len(vocab.TEXTURE_CLASSES):
            raise ValueError(f"label record: texture {self.texture} is not an index into vocab.TEXTURE_CLASSES")

    @classmethod
    def from_sample(cls, sample: Mapping[str, Any]) -> LabelRecord:
        """The record of one sample (``Dataset.__getitem__``'s dict; extra keys are ignored)."""
        if isinstance(sample, LabelRecord):
            return sample
        missing = [k for k in labels.LABEL_FIELDS if k not in sample]
        if missing:
            raise ValueError(f"label record: missing key(s) {', '.join(map(repr, missing))}; a sample needs {', '.join(labels.LABEL_FIELDS)}")
        return cls(**{k: sample[k] for k in labels.LABEL_FIELDS})

    @property
    def contact(self) -> bool:
        return self.position_valid


assert {f.name for f in dataclasses.fields(LabelRecord)} == set(labels.LABEL_FIELDS), "LabelRecord must hold labels.LABEL_FIELDS"


# ------------------------------------------------------------------------------------------- values


def check_style(style: str) -> str:
    """``style`` if it is one of ``STYLES``, else a ValueError naming them."""
    if style not in STYLES:
        raise ValueError(f"unknown description style {style!r}; styles: {', '.join(STYLES)}")
    return style


def _bin(kind: str, x: float) -> tuple[str, float]:
    tok = numeric_tokens.token(kind, x)
    return tok, numeric_tokens.value(tok)[1]


def _axis_bin(axis_deg: float) -> tuple[str, float]:
    # Axes live on [0, 180): a value that rounds to 180 is the axis 0 (``<principal_0>``).
    _, v = _bin("principal", axis_deg % 180.0)
    return _bin("principal", v % 180.0)


def _fmt(kind: str, v: float) -> str:
    return numeric_tokens.KINDS[kind].format(v)


def article(phrase: str) -> str:
    """"a" or "an" before ``phrase`` (by sound: "an 8 %", "an 11 %", "a U-shaped", "an irregular")."""
    m = re.match(r"(\d+)", phrase)
    if m:
        n = m.group(1)
        return "an" if n.startswith("8") or n in ("11", "18") else "a"
    c = phrase[:1].lower()
    if c in "aeio" and c:
        return "an"
    if c == "u":
        return "a" if phrase[1:2] == "-" else "an"
    return "a"


@dataclasses.dataclass(frozen=True)
class _Values:
    """One record's phrases in one style."""

    objects: tuple[str, ...]  # object noun phrases without article: the canonical one first
    contact: bool
    depth: str = ""
    position: str = ""
    area: str = ""
    axis: str | None = None
    slide: str | None = None
    twist: str | None = None


def _values(record: LabelRecord, style: str, image_size: Sequence[int] | None) -> _Values:
    shaped = f"{SHAPE_WORDS[labels.SHAPE_CLASSES[record.shape]]} object" if record.shape_valid else "object"
    texture = TEXTURE_WORDS[vocab.TEXTURE_CLASSES[record.texture]] if record.texture_valid else None
    objects = (f"{texture} {shaped}", f"{shaped} with a {texture} surface") if texture else (shaped,)
    if not record.contact:
        return _Values(objects=objects, contact=False)
    dtok, dv = _bin("depth", record.depth)
    atok, av = _bin("area", record.area)
    if style == "words":
        depth = next(adv for cut, _, adv in DEPTH_CUTS if dv < cut)
        area = area_word(av)
        position = f"the {REGION_WORDS[record.position_region]}"
    else:
        if image_size is None:
            raise ValueError(f"style {style!r} needs the tactile image_size (H, W) to normalise position_px")
        try:
            h, w = (int(s) for s in image_size)
        except (TypeError, ValueError):
            raise ValueError(f"image_size must be (H, W) pixels, got {image_size!r}") from None
        if h <= 0 or w <= 0:
            raise ValueError(f"image_size must be positive (H, W) pixels, got {image_size!r}")
        xtok, xv = _bin("pos_x", record.position_px[0] / w)
        ytok, yv = _bin("pos_y", record.position_px[1] / h)
        if style == "tokens":
            depth, area, position = dtok, atok, f"{xtok} {ytok}"
        else:
            depth = f"{_fmt('depth', dv)} mm"
            area = f"{int(round(av * 100))} %"
            position = f"({_fmt('pos_x', xv)}, {_fmt('pos_y', yv)})"
    axis = slide = twist = None
    if record.axis_valid:
        tok, v = _axis_bin(record.axis_deg)
        axis = {"tokens": tok, "numbers": f"{_fmt('principal', v)} degrees", "words": f"the {axis_word(v)}"}[style]
    if record.slide_valid:
        tok, v = _bin("slide", record.slide_deg)
        slide = {"tokens": f"towards {tok}", "numbers": f"towards {_fmt('slide', v)} degrees",
                 "words": SLIDE_PHRASES[slide_word(v)]}[style]
    if record.twist_valid:
        twist = TWIST_WORDS[record.twist_sign]
    return _Values(objects=objects, contact=True, depth=depth, position=position, area=area, axis=axis, slide=slide, twist=twist)


# ------------------------------------------------------------------------------------------ grammar


def _join(items: Sequence[str]) -> str:
    """"x", "x and y", "x, y and z"."""
    items = list(items)
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + " and " + items[-1]


def upper_first(s: str) -> str:
    """``s`` with its first letter upper-cased (the rest kept: "a U-shaped ..." -> "A U-shaped ...")."""
    return s[:1].upper() + s[1:]


def with_article(obj: str) -> str:
    """``obj`` after its indefinite article: "an irregular object", "a U-shaped cylindrical object"."""
    return f"{article(obj)} {obj}"


# Motion clauses: participle and finite (third person, the object as subject) forms.
_MOTION_PART: dict[str, tuple[str, ...]] = {
    "axis": ("oriented along {}", "aligned with {}", "with its main axis along {}", "with its principal axis along {}"),
    "slide": ("sliding {}", "shearing {}", "dragged {}", "slipping {}"),
    "twist": ("twisting {}", "rotating {}", "turning {}"),
}
_MOTION_FIN: dict[str, tuple[str, ...]] = {
    "axis": ("is oriented along {}", "is aligned with {}", "has its main axis along {}", "lies along {}"),
    "slide": ("slides {}", "shears {}", "is dragged {}", "slips {}"),
    "twist": ("twists {}", "rotates {}", "turns {}"),
}
_PRESS_PART = ("pressed {d} at {p}", "indented {d} at {p}", "pushed {d} into the sensor at {p}", "pressed {d} into the gel at {p}")
_PRESS_PASSIVE = ("is pressed {d} at {p}", "is pushed {d} into the sensor at {p}", "is pressed {d} into the gel at {p}")
_PRESS_ACTIVE = ("presses {d} into the sensor at {p}", "indents the gel {d} at {p}", "pushes {d} into the gel at {p}")
_PRESS_SENSOR = ("The sensor presses {d} into {o} at {p}", "The sensor is pushed {d} into {o} at {p}",
                 "The sensor is pressed {d} against {o} at {p}")
_PRESS_GEL = ("The gel is indented {d} by {o} at {p}", "The gel is pressed {d} by {o} at {p}",
              "The sensor surface is indented {d} by {o} at {p}")
_AREA_WITH = ("with {a} contact area", "with {a} contact patch", "with {a} footprint", "over {a} contact patch")
_AREA_SENTENCE = ("The contact area is {}", "The contact patch is {}", "Its footprint is {}", "The footprint is {}")
_SUBJECTS = ("It", "The object", "The contact")
_NO_CONTACT = (
    "{O}, not in contact with the sensor.", "{O}, not touching the sensor.", "{O} is not in contact with the sensor.",
    "{O} is not touching the sensor.", "{O} does not touch the sensor.", "{O} does not press into the sensor.",
    "The sensor is not in contact with {o}.", "The sensor is not touching {o}.", "The sensor does not touch {o}.",
    "There is no contact between the sensor and {o}.", "No contact between the sensor and {o}.",
    "The gel is not indented by {o}.", "{O}, with no contact on the sensor.", "{O}. It does not touch the sensor.",
)


class _Pick:
    """Synonym choices: the first of every bank (the base description), or seeded random ones."""

    def __init__(self, rng: random.Random | None):
        self.rng = rng

    def __call__(self, options: Sequence[str]) -> str:
        return options[0] if self.rng is None else self.rng.choice(options)

    def order(self, items: list[str]) -> list[str]:
        return list(items) if self.rng is None else self.rng.sample(items, len(items))


class _Parts:
    """The phrases of one rendering (synonyms and clause order already chosen)."""

    def __init__(self, v: _Values, pick: _Pick):
        self.v, self.pick = v, pick
        self.obj = with_article(pick(v.objects))
        self.motion = pick.order([k for k in ("axis", "slide", "twist") if getattr(v, k) is not None])

    def fmt(self, template: str) -> str:
        return template.format(d=self.v.depth, p=self.v.position, o=self.obj)

    def area_with(self) -> str:
        return self.pick(_AREA_WITH).format(a=f"{article(self.v.area)} {self.v.area}")

    def area_sentence(self) -> str:
        return self.pick(_AREA_SENTENCE).format(self.v.area) + "."

    def part(self) -> list[str]:
        return [self.pick(_MOTION_PART[k]).format(getattr(self.v, k)) for k in self.motion]

    def fin(self) -> list[str]:
        return [self.pick(_MOTION_FIN[k]).format(getattr(self.v, k)) for k in self.motion]


# Each form renders one sentence structure; ``needs_motion`` forms exist only with a motion clause.
def _f_fragment(x: _Parts) -> str:  # the paper's template (the base description)
    return f"{upper_first(x.obj)}, {_join([x.fmt(x.pick(_PRESS_PART)) + ' ' + x.area_with(), *x.part()])}."


def _f_fragment_area_first(x: _Parts) -> str:
    return f"{upper_first(x.obj)} {x.area_with()}, {_join([x.fmt(x.pick(_PRESS_PART)), *x.part()])}."


def _f_passive(x: _Parts) -> str:
    return f"{upper_first(x.obj)} {_join([x.fmt(x.pick(_PRESS_PASSIVE)) + ' ' + x.area_with(), *x.fin()])}."


def _f_object_active(x: _Parts) -> str:
    return f"{upper_first(x.obj)} {_join([x.fmt(x.pick(_PRESS_ACTIVE)) + ' ' + x.area_with(), *x.fin()])}."


def _f_sensor(x: _Parts) -> str:
    head = f"{x.fmt(x.pick(_PRESS_SENSOR))} {x.area_with()}"
    return f"{head}, while the object {_join(x.fin())}." if x.motion else f"{head}."


def _f_gel(x: _Parts) -> str:
    head = f"{x.fmt(x.pick(_PRESS_GEL))} {x.area_with()}"
    return f"{head}; the object {_join(x.fin())}." if x.motion else f"{head}."


def _f_split_passive(x: _Parts) -> str:
    return f"{upper_first(x.obj)} {x.fmt(x.pick(_PRESS_PASSIVE))} {x.area_with()}. {x.pick(_SUBJECTS)} {_join(x.fin())}."


def _f_split_fragment(x: _Parts) -> str:
    return f"{upper_first(x.obj)}, {x.fmt(x.pick(_PRESS_PART))} {x.area_with()}. {x.pick(_SUBJECTS)} {_join(x.fin())}."


def _f_split_sensor(x: _Parts) -> str:
    return f"{x.fmt(x.pick(_PRESS_SENSOR))} {x.area_with()}. The object {_join(x.fin())}."


def _f_area_sentence(x: _Parts) -> str:
    return f"{upper_first(x.obj)} {_join([x.fmt(x.pick(_PRESS_PASSIVE)), *x.fin()])}. {x.area_sentence()}"


def _f_area_sentence_active(x: _Parts) -> str:
    return f"{upper_first(x.obj)} {_join([x.fmt(x.pick(_PRESS_ACTIVE)), *x.fin()])}. {x.area_sentence()}"


def _f_area_sentence_gel(x: _Parts) -> str:
    head = f"{x.fmt(x.pick(_PRESS_GEL))}. {x.area_sentence()}"
    return f"{head} The object {_join(x.fin())}." if x.motion else head


def _f_area_sentence_sensor(x: _Parts) -> str:
    head = x.fmt(x.pick(_PRESS_SENSOR))
    head = f"{head}, while the object {_join(x.fin())}." if x.motion else f"{head}."
    return f"{head} {x.area_sentence()}"


_FORMS: tuple[tuple[Callable[[_Parts], str], bool], ...] = (
    (_f_fragment, False), (_f_fragment_area_first, False), (_f_passive, False), (_f_object_active, False),
    (_f_sensor, False), (_f_gel, False), (_f_split_passive, True), (_f_split_fragment, True),
    (_f_split_sensor, True), (_f_area_sentence, False), (_f_area_sentence_active, False),
    (_f_area_sentence_gel, False), (_f_area_sentence_sensor, False),
)


def _no_contact(v: _Values, pick: _Pick) -> str:
    o = with_article(pick(v.objects))
    return pick(_NO_CONTACT).format(O=upper_first(o), o=o)


def _base(v: _Values) -> str:
    pick = _Pick(None)
    return _f_fragment(_Parts(v, pick)) if v.contact else _no_contact(v, pick)


# --------------------------------------------------------------------------------------------- API


def _record(record: LabelRecord | Mapping[str, Any]) -> LabelRecord:
    return record if isinstance(record, LabelRecord) else LabelRecord.from_sample(record)


def describe(record: LabelRecord | Mapping[str, Any], style: str, image_size: Sequence[int] | None = None) -> str:
    """The base description of ``record`` in ``style`` (paraphrase 0). ``image_size`` (H, W) of the
    tactile image is needed by the tokens and numbers styles of a record with contact."""
    check_style(style)
    return _base(_values(_record(record), style, image_size))


def paraphrases(
    record: LabelRecord | Mapping[str, Any], style: str, n: int = 10, seed: int = 0, image_size: Sequence[int] | None = None
) -> list[str]:
    """``n`` distinct descriptions of ``record`` with the same content (``content_units``): the base
    description first, then seeded grammar variants (one per structural form in turn, in a seeded
    order, with seeded synonyms and clause orders). Deterministic for a seed. A record without
    contact has 14 phrasings (so ``n`` <= 14 there); one with contact has hundreds or more."""
    check_style(style)
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n must be a positive int, got {n!r}")
    n = int(n)
    v = _values(_record(record), style, image_size)
    base = _base(v)
    out, seen = [base], {base}
    rng = random.Random(int(seed))
    pick = _Pick(rng)
    if not v.contact:
        variants = []
        for o in v.objects:
            variants += [t.format(O=upper_first(with_article(o)), o=with_article(o)) for t in _NO_CONTACT]
        variants = [t for t in dict.fromkeys(variants) if t != base]
        rng.shuffle(variants)
        out += variants[: n - 1]
    else:
        has_motion = any(getattr(v, k) is not None for k in ("axis", "slide", "twist"))
        forms = [f for f, needs_motion in _FORMS if has_motion or not needs_motion]
        rng.shuffle(forms)
        tries = 0
        while len(out) < n and tries < 100 * n:
            text = forms[tries % len(forms)](_Parts(v, pick))
            tries += 1
            if text not in seen:
                seen.add(text)
                out.append(text)
    if len(out) < n:
        raise ValueError(f"only {len(out)} distinct paraphrases of this record exist here, {n} asked")
    return out


CLAUSE_SLOTS = ("depth", "position", "area", "axis", "slide", "twist", "object")


def _interleave(banks: Sequence[Sequence[str]]) -> list[str]:
    """The first of every bank, then the second of every bank, ...: any first k spread over the voices."""
    out = [b[i] for i in range(max(len(b) for b in banks)) for b in banks if i < len(b)]
    return list(dict.fromkeys(out))


def clause_sentences(slot: str, phrase: str) -> list[str]:
    """Every sentence form the caption grammar has for one clause alone: ``phrase`` in ``slot`` on a
    bare object ("an object"), the other values left out (the zero-shot prompts). The first is the
    base description's clause ("An object, pressed <depth_0.8>."); the rest come from the grammar's
    own banks, interleaved voice by voice (fragment, passive, the object / sensor / gel as subject),
    so any first few spread over the voices. ``slot`` "object": ``phrase`` is the object's noun
    phrase with its article ("a smooth object"), and the press is stated without values."""
    if slot not in CLAUSE_SLOTS:
        raise ValueError(f"unknown clause slot {slot!r}; choose from {CLAUSE_SLOTS}")
    obj = "an object"
    if slot in ("depth", "position"):
        def fill(t: str) -> str:
            t = t.replace(" at {p}", "").replace("{d}", phrase) if slot == "depth" else t.replace(" {d}", "").replace("{p}", phrase)
            return t.replace("{o}", obj)
        banks = [[f"An object, {fill(t)}." for t in _PRESS_PART], [f"An object {fill(t)}." for t in _PRESS_PASSIVE],
                 [f"An object {fill(t)}." for t in _PRESS_ACTIVE], [f"{fill(t)}." for t in _PRESS_SENSOR],
                 [f"{fill(t)}." for t in _PRESS_GEL]]
    elif slot == "area":
        with_area = f"{article(phrase)} {phrase}"
        banks = [[f"An object {t.format(a=with_area)}." for t in _AREA_WITH], [f"{t.format(phrase)}." for t in _AREA_SENTENCE]]
    elif slot == "object":
        bare = lambda t: t.replace(" {d}", "").replace(" at {p}", "").replace("{o}", phrase)  # noqa: E731
        banks = [[f"{upper_first(phrase)}."], [f"{upper_first(phrase)} {bare(t)}." for t in _PRESS_ACTIVE],
                 [f"{bare(t)}." for t in _PRESS_SENSOR], [f"{bare(t)}." for t in _PRESS_GEL]]
    else:
        comma = "," if slot == "axis" else ""  # the zero-shot's base prompts, as they always were
        banks = [[f"An object{comma} {t.format(phrase)}." for t in _MOTION_PART[slot]], [f"An object {t.format(phrase)}." for t in _MOTION_FIN[slot]]]
    return _interleave(banks)


def describe_sample(
    sample: LabelRecord | Mapping[str, Any],
    style: str,
    image_size: Sequence[int] | None = None,
    paraphrase: int | None = None,
    seed: int = 0,
) -> str:
    """A sample's description: the base one (``paraphrase=None`` or 0) or paraphrase ``k`` of
    ``paraphrases(..., n=max(10, k + 1), seed=seed)``."""
    if paraphrase is None:
        return describe(sample, style, image_size)
    k = int(paraphrase)
    if k < 0:
        raise ValueError(f"paraphrase index must be >= 0, got {paraphrase!r}")
    return paraphrases(sample, style, n=max(10, k + 1), seed=seed, image_size=image_size)[k]


# ---------------------------------------------------------------------------------- content checker

_TOKEN_RE = re.compile(r"<[^<>\s]*>")
_NUMBER_UNIT_RE = re.compile(r"\((\d+(?:\.\d+)?), (\d+(?:\.\d+)?)\)|(\d+(?:\.\d+)?) (mm|%|degrees)(?!\w)")
_BARE_NUMBER_RE = re.compile(r"\d+(?:\.\d+)?")


def _word_units() -> list[tuple[str, str]]:
    units = [(adv, f"depth:{cat}") for _, cat, adv in DEPTH_CUTS]
    units += [(w, f"area:{w}") for _, w in AREA_CUTS]
    units += [(f"the {w}", f"position:{w}") for w in REGION_WORDS]
    units += [(f"the {w}", f"axis:{w}") for w in AXIS_WORDS]
    units += [(p, f"slide:{w}") for w, p in SLIDE_PHRASES.items()]
    # Longest first, so "to the upper left" (slide) wins over "the upper left" (position) and
    # "counter-clockwise" over "clockwise".
    return sorted(units, key=lambda u: -len(u[0]))


_WORD_UNITS = _word_units()
_WORD_RE = re.compile(r"\b(" + "|".join(re.escape(p) for p, _ in _WORD_UNITS) + r")\b")
_WORD_TAG = dict(_WORD_UNITS)
_TWIST_RE = re.compile(r"\b(counter-clockwise|clockwise)\b")


def content_units(text: str, style: str) -> Counter:
    """The multiset of content units of a description, for checking paraphrases keep them exactly.

    * tokens: every ``<...>`` token (e.g. ``"<depth_2.1>"``);
    * numbers: every number with its unit: ``"2.1 mm"``, ``"21 %"``, ``"(0.45, 0.60)"``, ``"90 degrees"``;
    * words: every qualitative term, tagged: ``"depth:light"``, ``"area:small"``, ``"position:centre"``,
      ``"axis:vertical"``, ``"slide:upper left"``;

    plus, in every style, the twist direction (``"twist:clockwise"``). Anything number-like left over
    outside the style's units is counted too, as ``"stray:..."`` (so a leak shows up as a difference).
    """
    check_style(style)
    units: Counter = Counter(f"twist:{m}" for m in _TWIST_RE.findall(text))
    rest = _TWIST_RE.sub(" ", text)
    if style == "tokens":
        toks = _TOKEN_RE.findall(rest)
        units.update(toks)
        rest = _TOKEN_RE.sub(" ", rest)
    elif style == "numbers":
        for m in _NUMBER_UNIT_RE.finditer(rest):
            units[f"({m.group(1)}, {m.group(2)})" if m.group(1) else f"{m.group(3)} {m.group(4)}"] += 1
        rest = _NUMBER_UNIT_RE.sub(" ", rest)
    else:
        units.update(_WORD_TAG[m] for m in _WORD_RE.findall(rest))
        rest = _WORD_RE.sub(" ", rest)
    units.update(f"stray:{t}" for t in _TOKEN_RE.findall(rest))
    units.update(f"stray:{t}" for t in _BARE_NUMBER_RE.findall(_TOKEN_RE.sub(" ", rest)))
    return units
