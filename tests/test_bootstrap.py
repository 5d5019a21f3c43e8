"""The touch-clustered bootstrap of a paired accuracy difference (``eval.bootstrap``)."""

import numpy as np
import pytest

from fgcltp_jax.eval import bootstrap


def _counts(correct, touch):
    return {"depth": bootstrap.touch_counts(correct, touch)}


def test_touch_counts_sum_each_touch():
    got = bootstrap.touch_counts([True, False, True, True], [7, 7, 3, 9])
    assert got == {"touch": [3, 7, 9], "correct": [1, 1, 1], "count": [1, 2, 1]}
    with pytest.raises(ValueError, match="differ in length"):
        bootstrap.touch_counts([True], [1, 2])


def test_identical_variants_differ_by_exactly_zero():
    rng = np.random.default_rng(0)
    correct, touch = rng.random(400) < 0.7, np.repeat(np.arange(50), 8)
    got = bootstrap.paired_difference([_counts(correct, touch)], [_counts(correct, touch)], ["depth"])
    assert got["depth"] == {"mean": 0.0, "low": 0.0, "high": 0.0, "apart": False}


def test_interval_matches_the_normal_approximation_for_independent_frames():
    """One frame a touch: the bootstrap sd of a paired difference is the sd of the per-frame
    differences over sqrt(n) (within the draws' noise)."""
    rng = np.random.default_rng(1)
    n = 2000
    a, b = rng.random(n) < 0.8, rng.random(n) < 0.7
    touch = np.arange(n)
    got = bootstrap.paired_difference([_counts(a, touch)], [_counts(b, touch)], ["depth"], draws=4000)["depth"]
    assert got["mean"] == pytest.approx(a.mean() - b.mean())
    half = 1.96 * np.std(a.astype(float) - b, ddof=1) / np.sqrt(n)
    assert (got["high"] - got["low"]) / 2 == pytest.approx(half, rel=0.1)
    assert got["apart"]


def test_frames_of_one_touch_are_resampled_together():
    """When a touch's 8 frames are all right or all wrong, the test holds 50 independent draws, not 400:
    the touch-clustered interval is wider than one that takes the frames apart."""
    rng = np.random.default_rng(2)
    right = np.repeat(rng.random(50) < 0.6, 8)
    wrong = np.zeros(400, bool)
    clustered = bootstrap.paired_difference([_counts(right, np.repeat(np.arange(50), 8))], [_counts(wrong, np.repeat(np.arange(50), 8))], ["depth"])
    apart = bootstrap.paired_difference([_counts(right, np.arange(400))], [_counts(wrong, np.arange(400))], ["depth"])
    width = lambda g: g["depth"]["high"] - g["depth"]["low"]  # noqa: E731
    assert clustered["depth"]["mean"] == apart["depth"]["mean"] == pytest.approx(right.mean())
    assert width(clustered) > 2 * width(apart)


def test_seeds_average_and_averages_over_tasks():
    touch = np.arange(100)
    ones, zeros, half = np.ones(100, bool), np.zeros(100, bool), np.arange(100) % 2 == 0
    variant = [{"depth": bootstrap.touch_counts(ones, touch), "area": bootstrap.touch_counts(half, touch)},
               {"depth": bootstrap.touch_counts(half, touch), "area": bootstrap.touch_counts(half, touch)}]
    reference = [{"depth": bootstrap.touch_counts(zeros, touch), "area": bootstrap.touch_counts(half, touch)}] * 2
    got = bootstrap.paired_difference(variant, reference, ["depth", "area", "slide"], averages={"mean of two": ["depth", "area"]})
    assert got["depth"]["mean"] == pytest.approx(0.75) and got["area"]["mean"] == 0.0
    assert got["mean of two"]["mean"] == pytest.approx(0.375) and "slide" not in got and "average" not in got
    with pytest.raises(ValueError, match="paired seeds"):
        bootstrap.paired_difference(variant, reference[:1], ["depth"])
    with pytest.raises(ValueError, match="other test frames"):
        bootstrap.paired_difference([{"depth": bootstrap.touch_counts(ones[:50], touch[:50])}], [reference[0]], ["depth"])


def test_paired_table_pairs_seed_rows_and_single_runs():
    touch = np.repeat(np.arange(40), 4)
    rng = np.random.default_rng(3)
    row = lambda p: {"depth": {"by_touch": bootstrap.touch_counts(rng.random(160) < p, touch)}}  # noqa: E731
    seeds = {"fgcltp s0": row(0.5), "fgcltp s1": row(0.5), "cltp s0": row(0.9), "cltp s1": row(0.9), "cltp s2": row(0.9)}
    table, numbers = bootstrap.paired_table("t", "title", seeds, ["depth"], "fgcltp")
    assert [r[:2] for r in table.rows] == [("cltp", 2)] and numbers["cltp"]["depth"]["apart"]
    assert table.header == ("method", "pairs", "depth", "average")
    table, numbers = bootstrap.paired_table("t", "title", {"fgcltp": row(0.5), "cltp": row(0.5)}, ["depth"], "fgcltp")
    assert table.rows[0][:2] == ("cltp", 1)
    assert bootstrap.paired_table("t", "title", {"cltp": row(0.5)}, ["depth"], "fgcltp") == (None, {})


def test_touch_sums_and_a_statistic_of_them():
    got = bootstrap.touch_sums([7, 7, 3], error=[1.0, 2.0, 4.0])
    assert got == {"touch": [3, 7], "count": [1, 2], "error": [4.0, 3.0]}
    with pytest.raises(ValueError, match="NaN"):
        bootstrap.touch_sums([1, 2], error=[1.0, np.nan])
    with pytest.raises(ValueError, match="differ in length"):
        bootstrap.touch_sums([1, 2], error=[1.0])
    mean_error = lambda task, s: s["error"] / s["count"]  # noqa: E731
    rng = np.random.default_rng(5)
    touch = np.repeat(np.arange(60), 3)
    low, high = rng.random(180), rng.random(180) + 0.5
    got = bootstrap.paired_difference([{"depth": bootstrap.touch_sums(touch, error=high)}], [{"depth": bootstrap.touch_sums(touch, error=low)}],
                                      ["depth"], averages={}, statistic=mean_error)
    assert got["depth"]["mean"] == pytest.approx(high.mean() - low.mean()) and got["depth"]["apart"] and set(got) == {"depth"}
    with pytest.raises(ValueError, match="other fields"):
        bootstrap.paired_difference([{"depth": bootstrap.touch_sums(touch, error=high)}] * 2,
                                    [{"depth": bootstrap.touch_sums(touch, error=low)}, {"depth": bootstrap.touch_sums(touch, other=low)}],
                                    ["depth"], statistic=mean_error)
