"""The numeric-token vocabulary: round trips and the out-of-range rule."""

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from fgcltp_jax.text import numeric_tokens as nt


def test_sizes_and_order():
    sizes = {k: nt.KINDS[k].count for k in nt.KINDS}
    assert sizes == {"depth": 41, "area": 100, "principal": 72, "slide": 72, "pos_x": 21, "pos_y": 21}
    tokens = nt.all_tokens()
    assert len(tokens) == len(set(tokens)) == sum(sizes.values())
    assert tokens[0] == "<depth_0.0>" and tokens[40] == "<depth_4.0>" and tokens[41] == "<area_0.01>"
    assert all(t == t.lower() for t in tokens)
    assert [nt.token_index(t) for t in tokens] == list(range(len(tokens)))


def test_every_token_round_trips():
    for tok in nt.all_tokens():
        kind, value = nt.value(tok)
        assert nt.token(kind, value) == tok


@given(st.floats(0.0, 4.0))
def test_depth_value_to_token_to_value_is_the_nearest_bin(x):
    kind, v = nt.value(nt.token("depth", x))
    assert kind == "depth" and abs(v - x) <= 0.05 + 1e-9


@given(st.floats(-720.0, 720.0))
def test_angles_wrap(x):
    _, v = nt.value(nt.token("slide", x))
    diff = (v - x) % 360.0
    assert min(diff, 360.0 - diff) <= 2.5 + 1e-6


def test_out_of_range_clamps_and_invalid_raises():
    assert nt.token("depth", 4.3) == "<depth_4.0>" and nt.token("depth", -1.0) == "<depth_0.0>"
    assert nt.token("area", 0.004) == "<area_0.01>" and nt.token("area", 1.7) == "<area_1.00>"
    # The vocabulary wraps angles modulo 360; folding an axis into [0, 180) is the caption's job.
    assert nt.token("principal", 360.0) == "<principal_0>" and nt.token("principal", 178.0) == "<principal_180>"
    assert nt.token("pos_x", 1.2) == "<pos_x_1.00>"
    for bad in (math.nan, math.inf):
        with pytest.raises(ValueError, match="not finite"):
            nt.token("depth", bad)
    with pytest.raises(KeyError, match="known"):
        nt.token("force", 1.0)
    for junk in ("<depth_9.9>", "<depth_2.15>", "depth_2.1", "<DEPTH_2.1>"):
        with pytest.raises(ValueError):
            nt.value(junk)


def test_words():
    assert nt.words("<depth_2.1>") == "depth 2.1 mm"
    assert nt.words("<principal_90>") == "axis 90 degrees"


def test_nearest_clamps_a_malformed_or_out_of_range_token():
    assert nt.nearest("<depth_9.9>") == "<depth_4.0>"
    assert nt.nearest("<depth_2.10>") == "<depth_2.1>"
    assert nt.nearest("<DEPTH_-1>") == "<depth_0.0>"
    assert nt.nearest("<slide_365>") == "<slide_5>"
    assert nt.nearest("<pos_x_0.47>") == "<pos_x_0.45>"
    for bad in ("<depth_nan>", "<depth_inf>", "<depth_abc>", "<force_1.0>"):
        with pytest.raises(ValueError, match=bad.replace(".", r"\.")):
            nt.nearest(bad)
    assert nt.span("depth") == "<depth_0.0> to <depth_4.0> by 0.1"
