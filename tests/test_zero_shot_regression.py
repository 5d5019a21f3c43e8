"""Zero-shot regression and text-to-touch retrieval: candidates as the captions write them, and the
scoring exact on a planted embedding."""

import numpy as np
import pytest

from fgcltp_jax.eval.zero_shot import candidates, prompt_sets
from fgcltp_jax.eval.zero_shot_regression import ESTIMATES, distance, error_statistic, score_slot, truths


def test_candidates_are_the_values_each_style_can_write():
    prompts, values = candidates("depth", "tokens")
    assert len(prompts) == 41 and prompts[21] == "An object, pressed <depth_2.1>." and values[21] == pytest.approx(2.1)
    assert candidates("depth", "numbers")[0][21] == "An object, pressed 2.1 mm."
    assert candidates("position", "tokens")[1].shape == (441, 2)
    assert candidates("position", "numbers")[0][0] == "An object, pressed at (0.00, 0.00)."
    axis, angles = candidates("axis", "tokens")
    assert len(axis) == 36 and angles.max() == 175 and axis[18] == "An object, oriented along <principal_90>."
    assert candidates("slide", "numbers")[0][9] == "An object sliding towards 45 degrees."
    words, centres = candidates("area", "words")
    assert len(words) == 4 and words[0] == "An object with a tiny contact area." and centres[0] == pytest.approx(0.01)
    assert len(candidates("slide", "words")[0]) == 8 and len(candidates("position", "words")[0]) == 9


def test_distances_are_physical_and_circular():
    assert distance("axis", 179.0, 1.0) == pytest.approx(2.0)
    assert distance("slide", 359.0, 1.0) == pytest.approx(2.0) and distance("slide", 90.0, 270.0) == pytest.approx(180.0)
    assert distance("area", 0.05, 0.02) == pytest.approx(3.0)  # percentage points of the face
    assert distance("position", np.array([0.1, 0.1]), np.array([0.4, 0.5])) == pytest.approx(50.0)


@pytest.mark.parametrize("slot", ["depth", "position", "slide"])
def test_a_planted_embedding_is_read_exactly(slot):
    _, values = candidates(slot, "tokens")
    k = len(values)
    text = np.eye(k)
    order = np.random.default_rng(0).permutation(k)
    touch, truth = np.eye(k)[order], values[order]  # touch i is exactly its value's prompt
    out = score_slot(slot, touch, text, values, truth, temperature=100.0, k=1)
    assert out["argmax_error"] == 0 and out["expected_error"] < 1e-9
    assert out["retrieval_error@1"] == 0 and out["retrieval_chance"] > 0 and out["queries"] == k
    if slot != "slide":
        assert out["spearman"] == pytest.approx(1.0)
    # a text side that knows nothing: every prompt alike, the expectation the candidates' mean
    blind = score_slot(slot, touch, np.ones((k, k)) / np.sqrt(k), values, truth, temperature=100.0, k=1)
    assert blind["expected_error"] > 0.1 * out["retrieval_chance"]
    with pytest.raises(ValueError, match="score_slot"):
        score_slot(slot, touch, text[:, :3], values, truth, temperature=1.0)


def test_per_touch_error_sums_average_to_the_errors():
    _, values = candidates("depth", "tokens")
    k = len(values)
    rng = np.random.default_rng(1)
    touch, truth = rng.normal(size=(3 * k, k)), rng.choice(values, 3 * k)
    touch /= np.linalg.norm(touch, axis=1, keepdims=True)
    ids = np.repeat(np.arange(k), 3)
    out = score_slot("depth", touch, np.eye(k), values, truth, temperature=10.0, touch_ids=ids)
    sums = {name: np.asarray(x, float).sum() for name, x in out["by_touch"].items() if name != "touch"}
    for estimate in ESTIMATES:
        assert error_statistic(estimate)("depth", sums) == pytest.approx(out[f"{estimate}_error"])
    assert out["by_touch"]["touch"] == list(range(k)) and out["by_touch"]["count"] == [3] * k
    with pytest.raises(ValueError, match="touch_ids"):
        score_slot("depth", touch, np.eye(k), values, truth, temperature=10.0, touch_ids=ids[:4])


def test_truths_normalise_position_and_mask_invalid_angles():
    fields = {"depth": np.array([1.0, 0.0]), "area": np.array([0.1, 0.0]), "position_px": np.array([[40.0, 30.0], [np.nan, np.nan]]),
              "position_valid": np.array([True, False]), "axis_deg": np.array([np.nan, 10.0]), "axis_valid": np.array([False, True]),
              "slide_deg": np.array([30.0, 0.0]), "slide_valid": np.array([True, True])}
    got = truths(fields, (60, 80))
    np.testing.assert_allclose(got["position"][0][0], [0.5, 0.5])
    assert got["position"][1].tolist() == [True, False] and got["axis"][1].tolist() == [False, False]
    assert got["slide"][1].tolist() == [True, False]


def test_fair_prompt_sets_hold_every_value_of_a_class_bin():
    sets = prompt_sets("tokens", forms=1)
    depth = sets["depth"]  # light < 0.5 <= shallow < 1.2 <= moderate < 2.2 <= deep
    assert [len(g) for g in depth] == [5, 7, 10, 19] and depth[1][0] == "An object, pressed <depth_0.5>."
    assert sum(len(g) for g in sets["position"]) == 441 and sum(len(g) for g in sets["slide"]) == 72
    assert all(len(g) == 1 for g in sets["twist"]) and all(len(g) == 1 for g in prompt_sets("words", forms=1)["depth"])
    assert "An object sliding towards <slide_20>." in sets["slide"][0] and "An object sliding towards <slide_25>." in sets["slide"][1]
    with pytest.raises(ValueError, match="forms"):
        prompt_sets("tokens", forms=0)


@pytest.mark.parametrize("style", ["tokens", "numbers", "words"])
def test_fair_prompt_sets_cross_every_value_with_the_sentence_forms(style):
    """Each value of a class in each of the first few forms of the grammar: distinct sentences, the
    base clause first, the class's own value in every one, several voices."""
    one, four = prompt_sets(style, forms=1), prompt_sets(style, forms=4)
    for task in one:
        for single, crossed in zip(one[task], four[task]):
            assert len(crossed) == 4 * len(single) == len(set(crossed)), task
            assert crossed[::4] == single  # every value's base clause leads its forms
    deep = four["depth"][3]
    assert any(p.startswith("The sensor") for p in deep) and any(" is pressed " in p for p in deep)
    phrase = "<depth_3.0>" if style == "tokens" else ("3.0 mm" if style == "numbers" else "deeply")
    assert sum(phrase in p for p in deep) == 4
