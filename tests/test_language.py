"""Contact-state descriptions: the three styles, clause dropping, paraphrases, and a real tiny dataset."""

import dataclasses
import math
import re
from collections import Counter

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fgcltp_jax.data import labels
from fgcltp_jax.data import language as L
from fgcltp_jax.text import numeric_tokens as nt
from fgcltp_jax.objects import vocab

NAN = math.nan
SQUARE = (128, 128)


def rec(**kw) -> L.LabelRecord:
    base = dict(
        depth=2.07, area=0.213, position_px=(57.4, 76.9), position_valid=True, position_region=4,
        axis_deg=91.0, axis_valid=True, slide_deg=133.0, slide_valid=True, twist_sign=-1, twist_valid=True,
        shape=labels.SHAPE_CLASSES.index("line"), shape_valid=True, object_class=vocab.SHAPE_CLASSES.index("u_cylinder"),
        texture=vocab.TEXTURE_CLASSES.index("ribbed"), texture_valid=True,
    )
    base.update(kw)
    return L.LabelRecord(**base)


A = rec()
B = rec(depth=0.34, area=0.083, position_px=(101.0, 20.0), position_region=1, axis_deg=NAN, axis_valid=False,
        slide_deg=350.0, twist_sign=1, shape=labels.SHAPE_CLASSES.index("irregular"),
        texture=vocab.TEXTURE_CLASSES.index("unknown"), texture_valid=False)
B_SIZE = (120, 160)
C = rec(depth=1.2, area=0.012, position_px=(64.0, 64.0), axis_deg=178.0, slide_deg=NAN, slide_valid=False,
        twist_sign=0, twist_valid=False, shape=labels.SHAPE_CLASSES.index("round"), object_class=vocab.SHAPE_CLASSES.index("sphere"),
        texture=0)
NO_CONTACT = rec(depth=0.0, area=0.0, position_px=(NAN, NAN), position_valid=False, position_region=-1,
                 axis_deg=NAN, axis_valid=False, slide_deg=NAN, slide_valid=False, twist_sign=0, twist_valid=False,
                 shape=-1, shape_valid=False, object_class=vocab.SHAPE_CLASSES.index("sphere"), texture=0)

EXPECTED = {
    ("tokens", "A"): "A ribbed line-like object, pressed <depth_2.1> at <pos_x_0.45> <pos_y_0.60> with a <area_0.21> "
                     "contact area, oriented along <principal_90>, sliding towards <slide_135> and twisting clockwise.",
    ("numbers", "A"): "A ribbed line-like object, pressed 2.1 mm at (0.45, 0.60) with a 21 % contact area, "
                      "oriented along 90 degrees, sliding towards 135 degrees and twisting clockwise.",
    ("words", "A"): "A ribbed line-like object, pressed moderately at the centre with a large contact area, "
                    "oriented along the vertical, sliding to the upper left and twisting clockwise.",
    ("tokens", "B"): "An irregular object, pressed <depth_0.3> at <pos_x_0.65> <pos_y_0.15> with a <area_0.08> contact area, "
                     "sliding towards <slide_350> and twisting counter-clockwise.",
    ("numbers", "B"): "An irregular object, pressed 0.3 mm at (0.65, 0.15) with an 8 % contact area, "
                      "sliding towards 350 degrees and twisting counter-clockwise.",
    ("words", "B"): "An irregular object, pressed lightly at the top with a medium contact area, "
                    "sliding to the right and twisting counter-clockwise.",
    ("tokens", "C"): "A smooth round object, pressed <depth_1.2> at <pos_x_0.50> <pos_y_0.50> with a <area_0.01> contact area "
                     "and oriented along <principal_0>.",
    ("numbers", "C"): "A smooth round object, pressed 1.2 mm at (0.50, 0.50) with a 1 % contact area and oriented along 0 degrees.",
    ("words", "C"): "A smooth round object, pressed moderately at the centre with a tiny contact area and oriented along the horizontal.",
}
RECORDS = {"A": (A, SQUARE), "B": (B, B_SIZE), "C": (C, SQUARE)}


def as_sample(r: L.LabelRecord) -> dict:
    """What ``Dataset.__getitem__`` returns for these fields (0-d numpy arrays of the stored dtypes)."""
    d = dataclasses.asdict(r)
    types = dict(depth=np.float32, area=np.float32, position_valid=np.bool_, position_region=np.int8, axis_deg=np.float32,
                 axis_valid=np.bool_, slide_deg=np.float32, slide_valid=np.bool_, twist_sign=np.int8, twist_valid=np.bool_,
                 shape=np.int8, shape_valid=np.bool_, object_class=np.int16, texture=np.int16, texture_valid=np.bool_)
    out = {k: np.array(d[k], dtype=t) for k, t in types.items()}
    out["position_px"] = np.array(d["position_px"], np.float32)
    out["markers"] = np.zeros((4, 3), np.float32)  # extra keys are ignored
    return out


def check_grammar(text: str) -> None:
    assert text.endswith("."), text
    assert "nan" not in text.lower() and "None" not in text, text
    assert "  " not in text and " ," not in text and ",," not in text and ", ." not in text and ".." not in text, text
    assert " ." not in text and text == text.strip(), text
    for sentence in re.split(r"(?<=\.) ", text):
        assert sentence[0].isupper(), text
    assert not re.search(r"\ba [aeio]", text) and not re.search(r"\ban (?![aeiou8]|1[18] )", text), text


def token_units(text: str) -> list[tuple[str, float]]:
    return sorted(nt.value(t) for t in re.findall(r"<[^<>]*>", text))


# ------------------------------------------------------------------------------------------ base text


@pytest.mark.parametrize("key", list(EXPECTED))
def test_exact_base_descriptions(key):
    style, name = key
    record, size = RECORDS[name]
    assert L.describe(record, style, size) == EXPECTED[key]
    assert L.paraphrases(record, style, seed=3, image_size=size)[0] == EXPECTED[key]
    assert L.describe_sample(as_sample(record), style, size) == EXPECTED[key]


def test_no_contact_is_short():
    for style in L.STYLES:
        text = L.describe(NO_CONTACT, style)  # needs no image size
        assert text == "A smooth object, not in contact with the sensor."  # no contact: no deformation shape
        assert sum(L.content_units(text, style).values()) == 0
        ps = L.paraphrases(NO_CONTACT, style, n=10, seed=1)
        assert len(set(ps)) == 10
        for p in ps:
            check_grammar(p)
    # Motion flags of a record without contact (labels never make one) do not leak a clause.
    odd = dataclasses.replace(NO_CONTACT, slide_deg=90.0, slide_valid=True)
    assert L.describe(odd, "words") == L.describe(NO_CONTACT, "words")
    with pytest.raises(ValueError, match="distinct paraphrases"):
        L.paraphrases(NO_CONTACT, "tokens", n=40)


CLAUSES = {
    "axis": (dict(axis_deg=NAN, axis_valid=False), ("oriented", "principal", "vertical")),
    "slide": (dict(slide_deg=NAN, slide_valid=False), ("sliding", "slide_", "135 degrees", "upper left")),
    "twist": (dict(twist_sign=0, twist_valid=False), ("twisting", "clockwise")),
}


@pytest.mark.parametrize("style", L.STYLES)
@pytest.mark.parametrize("dropped", [(), ("axis",), ("slide",), ("twist",), ("axis", "slide"), ("axis", "twist"),
                                     ("slide", "twist"), ("axis", "slide", "twist")])
def test_invalid_clauses_drop(style, dropped):
    changes = {}
    for c in dropped:
        changes.update(CLAUSES[c][0])
    text = L.describe(rec(**changes), style, SQUARE)
    check_grammar(text)
    for c in dropped:
        for word in CLAUSES[c][1]:
            assert word not in text, (word, text)
    kept = [c for c in ("axis", "slide", "twist") if c not in dropped]
    markers = {"axis": "oriented along", "slide": "sliding", "twist": "twisting"}
    for c in kept:
        assert markers[c] in text
    # One list "x, y and z": the last kept motion clause is joined with "and", the others with commas.
    commas = re.sub(r"\(.*?\)", "", text).count(",")
    assert commas == 1 + max(len(kept) - 1, 0)
    if kept:
        assert text.count(" and ") == 1 and f" and {markers[kept[-1]]}" in text
    else:
        assert text.endswith("contact area.") and " and " not in text


def test_all_optional_invalid():
    r = rec(**CLAUSES["axis"][0], **CLAUSES["slide"][0], **CLAUSES["twist"][0], texture_valid=False)
    assert L.describe(r, "tokens", SQUARE) == ("A line-like object, pressed <depth_2.1> at <pos_x_0.45> <pos_y_0.60> "
                                               "with a <area_0.21> contact area.")
    assert L.describe(r, "words", SQUARE) == "A line-like object, pressed moderately at the centre with a large contact area."


def test_shape_and_texture_words():
    assert set(L.SHAPE_WORDS) == set(labels.SHAPE_CLASSES) and set(L.OBJECT_WORDS) == set(vocab.SHAPE_CLASSES)
    assert L.OBJECT_WORDS["u_cylinder"] == "U-shaped cylindrical" and L.OBJECT_WORDS["household"] == "household"
    smooth = L.describe(rec(shape=labels.SHAPE_CLASSES.index("ring"), texture=0), "words", SQUARE)
    assert smooth.startswith("A smooth ring-shaped object,")
    unknown = L.describe(rec(texture=vocab.TEXTURE_CLASSES.index("unknown"), texture_valid=True), "words", SQUARE)
    assert unknown.startswith("A line-like object,")
    hidden = L.describe(rec(texture=vocab.TEXTURE_CLASSES.index("threaded"), texture_valid=False), "words", SQUARE)
    assert "threaded" not in hidden
    assert L.describe(rec(shape=labels.SHAPE_CLASSES.index("ellipse"), texture_valid=False), "words", SQUARE).startswith("An elliptical")
    assert L.describe(rec(shape_valid=False), "words", SQUARE).startswith("A ribbed object,")
    # The caption names the deformation shape, as the paper's template does, never the object's class.
    for style in L.STYLES:
        assert L.describe(rec(object_class=0), style, SQUARE) == L.describe(rec(object_class=5), style, SQUARE)
    for word in list(L.SHAPE_WORDS.values()) + list(L.OBJECT_WORDS.values()) + [w for w in L.TEXTURE_WORDS.values() if w]:
        assert not re.search(r"\d|<", word)
    with pytest.raises(ValueError, match="shape 7"):
        rec(shape=len(labels.SHAPE_CLASSES))
    with pytest.raises(ValueError, match="object_class"):
        rec(object_class=len(vocab.SHAPE_CLASSES))


# ------------------------------------------------------------------------------------ style contents


@pytest.mark.parametrize("name", list(RECORDS))
def test_tokens_round_trip_to_binned_values(name):
    record, (h, w) = RECORDS[name]
    text = L.describe(record, "tokens", (h, w))
    got = dict(token_units(text))
    assert len(got) == len(token_units(text))  # one token per kind
    want = {"depth": record.depth, "area": record.area, "pos_x": record.position_px[0] / w, "pos_y": record.position_px[1] / h}
    if record.axis_valid:
        want["principal"] = record.axis_deg
    if record.slide_valid:
        want["slide"] = record.slide_deg
    assert set(got) == set(want)
    for kind, x in want.items():
        v = nt.value(nt.token(kind, x))[1]
        if kind == "principal":
            v %= 180.0
            assert 0 <= got[kind] < 180
        assert got[kind] == pytest.approx(v), kind


def tokens_as_numbers(units: Counter) -> Counter:
    """The numbers style's units that carry the same values as a tokens style's units."""
    out, pos = Counter(), {}
    for unit, count in units.items():
        if not unit.startswith("<"):
            out[unit] += count
            continue
        kind, v = nt.value(unit)
        if kind == "depth":
            out[f"{v:.1f} mm"] += count
        elif kind == "area":
            out[f"{round(v * 100)} %"] += count
        elif kind in ("principal", "slide"):
            out[f"{int(v)} degrees"] += count
        else:
            pos[kind] = v
    if pos:
        out[f"({pos['pos_x']:.2f}, {pos['pos_y']:.2f})"] += 1
    return out


@pytest.mark.parametrize("name", list(RECORDS))
def test_numbers_carry_the_token_values(name):
    record, size = RECORDS[name]
    tokens = L.content_units(L.describe(record, "tokens", size), "tokens")
    numbers = L.content_units(L.describe(record, "numbers", size), "numbers")
    assert numbers == tokens_as_numbers(tokens)
    assert not any(u.startswith("stray:") for u in numbers)


@pytest.mark.parametrize("name", list(RECORDS))
def test_words_have_no_digits_or_tokens(name):
    record, size = RECORDS[name]
    for text in L.paraphrases(record, "words", n=12, image_size=size):
        assert not re.search(r"[0-9<>]", text), text


def test_word_cut_points():
    assert [L.depth_category(v) for v in (0.0, 0.4, 0.5, 1.1, 1.2, 2.1, 2.2, 4.0)] == [
        "light", "light", "shallow", "shallow", "moderate", "moderate", "deep", "deep"]
    assert [L.area_word(v) for v in (0.01, 0.02, 0.05, 0.06, 0.14, 0.15, 1.0)] == [
        "tiny", "small", "small", "medium", "medium", "large", "large"]
    assert [L.axis_word(v) for v in (0, 20, 25, 45, 65, 70, 90, 110, 115, 135, 155, 160, 175)] == [
        "horizontal", "horizontal", "rising diagonal", "rising diagonal", "rising diagonal", "vertical", "vertical",
        "vertical", "falling diagonal", "falling diagonal", "falling diagonal", "horizontal", "horizontal"]
    assert [L.slide_word(v) for v in range(0, 360, 45)] == list(L.SLIDE_WORDS)
    assert L.slide_word(20) == "right" and L.slide_word(25) == "upper right" and L.slide_word(340) == "right"
    # +y (90 degrees, sensor frame) is up in the image; the axis at 45 degrees rises to the right.
    assert L.slide_word(90) == "up" and L.slide_word(270) == "down"
    # Axes round onto [0, 180): 178 degrees is the axis 0.
    for axis, tok in ((178.0, "<principal_0>"), (179.99, "<principal_0>"), (177.4, "<principal_175>"), (358.0, "<principal_0>")):
        assert f"along {tok}" in L.describe(rec(axis_deg=axis), "tokens", SQUARE)


def test_articles():
    assert "with an 8 % contact area" in L.describe(rec(area=0.08), "numbers", SQUARE)
    assert "with an 11 % contact area" in L.describe(rec(area=0.11), "numbers", SQUARE)
    assert "with an 83 % contact area" in L.describe(rec(area=0.83), "numbers", SQUARE)
    assert "with a 21 % contact area" in L.describe(rec(area=0.21), "numbers", SQUARE)
    assert "with a 1 % contact area" in L.describe(rec(area=0.005), "numbers", SQUARE)


# ------------------------------------------------------------------------------------- paraphrases


@pytest.mark.parametrize("style", L.STYLES)
@pytest.mark.parametrize("name", list(RECORDS))
def test_paraphrases_keep_content(style, name):
    record, size = RECORDS[name]
    base = L.describe(record, style, size)
    ps = L.paraphrases(record, style, n=10, seed=0, image_size=size)
    assert len(ps) == 10 and len(set(ps)) == 10 and ps[0] == base
    want = L.content_units(base, style)
    assert want and not any(u.startswith("stray:") for u in want)
    for p in ps:
        check_grammar(p)
        assert L.content_units(p, style) == want, p
        assert ("counter-clockwise" in p) == ("counter-clockwise" in base)
    # Structural variety: one- and multi-sentence forms, several subjects.
    assert any(p.count(". ") >= 1 for p in ps) and any(p.count(". ") == 0 for p in ps[1:])
    assert len({p.split()[0] for p in ps}) >= 2


def test_paraphrases_deterministic_and_seeded():
    a = L.paraphrases(A, "tokens", n=10, seed=7, image_size=SQUARE)
    assert a == L.paraphrases(A, "tokens", n=10, seed=7, image_size=SQUARE)
    assert a != L.paraphrases(A, "tokens", n=10, seed=8, image_size=SQUARE)
    big = L.paraphrases(A, "words", n=60, seed=2, image_size=SQUARE)
    assert len(set(big)) == 60
    assert L.describe_sample(as_sample(A), "tokens", SQUARE, paraphrase=4, seed=7) == a[4]
    assert L.describe_sample(as_sample(A), "tokens", SQUARE, paraphrase=0, seed=7) == a[0] == L.describe(A, "tokens", SQUARE)


def test_paraphrase_k_is_the_same_sentence_in_every_style():
    swap = {"<depth_2.1>": "2.1 mm", "<area_0.21>": "21 %", "<pos_x_0.45> <pos_y_0.60>": "(0.45, 0.60)",
            "<principal_90>": "90 degrees", "<slide_135>": "135 degrees"}
    tokens = L.paraphrases(A, "tokens", n=15, seed=5, image_size=SQUARE)
    numbers = L.paraphrases(A, "numbers", n=15, seed=5, image_size=SQUARE)
    for t, n in zip(tokens, numbers):
        for k, v in swap.items():
            t = t.replace(k, v)
        assert t == n


# ---------------------------------------------------------------------------------------- errors


def test_errors():
    sample = as_sample(A)
    with pytest.raises(ValueError, match="tokens, numbers, words"):
        L.describe(A, "prose", SQUARE)
    with pytest.raises(ValueError, match="tokens, numbers, words"):
        L.content_units("x.", "prose")
    with pytest.raises(ValueError, match="'slide_valid'"):
        L.LabelRecord.from_sample({k: v for k, v in sample.items() if k != "slide_valid"})
    with pytest.raises(ValueError, match="axis_deg.*axis_valid"):
        L.LabelRecord.from_sample({**sample, "axis_deg": np.float32(np.nan)})
    with pytest.raises(ValueError, match="position_px.*position_valid"):
        L.LabelRecord.from_sample({**sample, "position_px": np.array([np.nan, 1.0], np.float32)})
    with pytest.raises(ValueError, match="depth"):
        L.LabelRecord.from_sample({**sample, "depth": np.float32(np.inf)})
    with pytest.raises(ValueError, match="twist_sign"):
        L.LabelRecord.from_sample({**sample, "twist_sign": np.int8(0)})
    with pytest.raises(ValueError, match="image_size"):
        L.describe(A, "tokens")
    assert L.describe(A, "words") == EXPECTED[("words", "A")]  # words need no image size
    with pytest.raises(ValueError, match="n must"):
        L.paraphrases(A, "words", n=0)
    # Invalid fields may hold NaN: the record is fine and the clause is gone.
    r = L.LabelRecord.from_sample({**sample, "axis_deg": np.float32(np.nan), "axis_valid": np.bool_(False)})
    assert r.axis_valid is False and "oriented" not in L.describe(r, "tokens", SQUARE)


# ------------------------------------------------------------------------------------ property test


@st.composite
def records(draw):
    h, w = draw(st.sampled_from([(128, 128), (96, 96), (120, 160)]))
    contact = draw(st.booleans()) or draw(st.booleans())
    flag = lambda: contact and draw(st.booleans())  # noqa: E731
    axis_valid, slide_valid, twist_valid = flag(), flag(), flag()
    angle = lambda hi: draw(st.floats(0.0, hi, exclude_max=True, allow_nan=False))  # noqa: E731
    u = draw(st.floats(0.0, w, allow_nan=False))
    v = draw(st.floats(0.0, h, allow_nan=False))
    r = L.LabelRecord(
        depth=draw(st.floats(0.0, 5.0)) if contact else 0.0,
        area=draw(st.floats(0.0, 1.0)) if contact else 0.0,
        position_px=(u, v) if contact else (NAN, NAN),
        position_valid=contact,
        position_region=int(min(v / h * 3, 2)) * 3 + int(min(u / w * 3, 2)) if contact else -1,
        axis_deg=angle(180.0) if axis_valid else NAN, axis_valid=axis_valid,
        slide_deg=angle(360.0) if slide_valid else NAN, slide_valid=slide_valid,
        twist_sign=draw(st.sampled_from([-1, 1])) if twist_valid else 0, twist_valid=twist_valid,
        shape=draw(st.integers(0, len(labels.SHAPE_CLASSES) - 1)) if contact else -1, shape_valid=contact,
        object_class=draw(st.integers(0, len(vocab.SHAPE_CLASSES) - 1)),
        texture=draw(st.integers(0, len(vocab.TEXTURE_CLASSES) - 1)),
        texture_valid=draw(st.booleans()),
    )
    return r, (h, w)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(records(), st.integers(0, 2**31 - 1))
def test_property_random_records(rw, seed):
    record, size = rw
    for style in L.STYLES:
        base = L.describe(record, style, size)
        check_grammar(base)
        want = L.content_units(base, style)
        assert not any(u.startswith("stray:") for u in want)
        for p in L.paraphrases(record, style, n=10, seed=seed, image_size=size):
            check_grammar(p)
            assert L.content_units(p, style) == want, (base, p)
        if style == "tokens":
            for kind, v in token_units(base):
                assert kind != "principal" or v < 180
        if style == "words":
            assert not re.search(r"[0-9<>]", base)
    tokens = L.content_units(L.describe(record, "tokens", size), "tokens")
    assert L.content_units(L.describe(record, "numbers", size), "numbers") == tokens_as_numbers(tokens)
    n_motion = record.contact * (record.axis_valid + record.slide_valid + record.twist_valid)
    assert L.describe(record, "words", size).count(" and ") == (n_motion > 0)


# -------------------------------------------------------------------------------------- real dataset


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from fgcltp_jax.data import generate as gen
    from fgcltp_jax.data.touches import TouchConfig

    root = tmp_path_factory.mktemp("language") / "data"
    ds = gen.generate(gen.GeneratorConfig(num_samples=24, touches_per_shard=4, touch=TouchConfig(points=16384)), root)
    return ds, tuple(ds.metadata["profile"]["image_size"])


def test_describe_every_sample_of_a_tiny_dataset(tiny):
    ds, size = tiny
    seen_clauses = Counter()
    for i in range(len(ds)):
        s = ds[i]
        record = L.LabelRecord.from_sample(s)
        for style in L.STYLES:
            text = L.describe_sample(s, style, size)
            check_grammar(text)
            want = L.content_units(text, style)
            for p in L.paraphrases(record, style, n=10, seed=i, image_size=size):
                assert L.content_units(p, style) == want
            if style == "words":
                assert not re.search(r"[0-9<>]", text)
        tokens = dict(token_units(L.describe(record, "tokens", size)))
        if bool(s["position_valid"]):
            assert tokens["depth"] == nt.value(nt.token("depth", float(s["depth"])))[1]
            assert tokens["area"] == nt.value(nt.token("area", float(s["area"])))[1]
            assert tokens["pos_x"] == nt.value(nt.token("pos_x", float(s["position_px"][0]) / size[1]))[1]
        assert ("principal" in tokens) == bool(s["axis_valid"] and s["position_valid"])
        assert ("slide" in tokens) == bool(s["slide_valid"] and s["position_valid"])
        # The caption names the stored deformation shape, and none without contact.
        named = [w for w in L.SHAPE_WORDS.values() if re.search(rf"\b{w}\b", L.describe_sample(s, "words", size).split(",")[0])]
        assert named == ([L.SHAPE_WORDS[labels.SHAPE_CLASSES[int(s["shape"])]]] if bool(s["shape_valid"]) else [])
        seen_clauses.update(k for k in ("axis_valid", "slide_valid", "twist_valid") if bool(s[k]))
    assert len(ds) == 24 and sum(seen_clauses.values()) > 0
