"""Probes on fine bins: the bins as documented, and errors in physical units that shrink when the
features hold the value."""

import numpy as np
import pytest

from fgcltp_jax.eval.fine_probes import binning, fine_classes, fine_probes
from tests.test_probes_regression import IMAGE, _labels, _linear_features


def test_fine_bins_are_the_documented_ones():
    rng = np.random.default_rng(1)
    sample = _labels(400, rng)
    bins = binning(sample)
    classes = fine_classes(sample, bins)
    depth, valid, truth = classes["depth"]
    np.testing.assert_array_equal(depth[valid], np.clip(np.floor(truth[valid] / 0.25), 0, 15))
    area, valid, _ = classes["area"]
    counts = np.bincount(area[valid], minlength=10)
    assert counts.size == 10 and counts.min() >= 0.08 * valid.sum()  # deciles: about a tenth each
    position, valid, _ = classes["position"]
    u, v = sample["position_px"][valid].T / np.array(IMAGE[::-1])[:, None]
    np.testing.assert_array_equal(position[valid], np.minimum((v * 5).astype(int), 4) * 5 + np.minimum((u * 5).astype(int), 4))
    slide, valid, _ = classes["slide"]
    assert slide[valid].max() <= 23
    # sectors centred on 0, 15, ...: 352.6 and 7.4 are in the first, 7.6 in the second, 352.4 in the last
    angles = {**sample, "slide_deg": np.resize([0.0, 7.4, 7.6, 352.6, 352.4], 400).astype(np.float32),
              "slide_valid": np.ones(400, bool), "position_valid": np.ones(400, bool)}
    assert fine_classes(angles, bins)["slide"][0][:5].tolist() == [0, 0, 1, 0, 23]
    assert bins["axis"]["centres"].size == 12 and bins["position"]["centres"].shape == (25, 2)
    with pytest.raises(ValueError, match="at least 10 training frames"):
        binning({k: v[:5] for k, v in sample.items()})


def test_fine_probes_read_what_the_features_hold():
    rng = np.random.default_rng(0)
    train, test = _labels(1500, rng), _labels(400, rng)
    train["features"], test["features"] = _linear_features(train, rng=rng), _linear_features(test, rng=rng)
    good = fine_probes(train, test)
    noise = {**test, "features": rng.normal(size=test["features"].shape).astype(np.float32)}
    blind = fine_probes({**train, "features": rng.normal(size=train["features"].shape).astype(np.float32)}, noise)
    for task in ("depth", "position", "slide"):
        assert good[task]["error"] < blind[task]["error"], task
        assert good[task]["accuracy"] > good[task]["majority"], task
    assert good["depth"]["unit"] == "mm" and good["depth"]["classes"] == 16 and good["position"]["classes"] == 25
