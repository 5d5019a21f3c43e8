"""Size classes for jitted shapes (``fgcltp_jax.shapes``) and the kernels that pad to them: a padded row
never shows in a result."""

import numpy as np
import pytest

from fgcltp_jax.data import augment
from fgcltp_jax.eval import probes
from fgcltp_jax.shapes import LARGE, pad_rows, padded_size
from fgcltp_jax.sensor import get_profile


def test_size_classes():
    assert [padded_size(n) for n in (0, 1, 8, 9, 20, 32, 33, 1000, LARGE)] == [8, 8, 8, 16, 32, 32, 64, 1024, 1024]
    assert padded_size(LARGE + 1) == 2 * LARGE and padded_size(3 * LARGE - 5) == 3 * LARGE
    assert padded_size(3, floor=1) == 4
    with pytest.raises(ValueError, match=">= 0"):
        padded_size(-1)


def test_pad_rows_repeats_the_last_row():
    a = np.arange(6).reshape(3, 2)
    np.testing.assert_array_equal(pad_rows(a, 5), [[0, 1], [2, 3], [4, 5], [4, 5], [4, 5]])
    assert pad_rows(a, 3) is a
    with pytest.raises(ValueError, match="down"):
        pad_rows(a, 2)
    with pytest.raises(ValueError, match="empty"):
        pad_rows(a[:0], 4)


def test_a_short_batch_of_clouds_equals_its_rows_of_a_full_one():
    rest = get_profile("gelstereo2").marker_rest()
    lattice = augment.Lattice.from_rest(rest)
    rng = np.random.default_rng(0)
    markers = (rest[None] + rng.normal(0, 0.05, (8, *rest.shape))).astype(np.float32)
    keep, angle = rng.random(markers.shape[:2]) > 0.05, rng.uniform(-0.2, 0.2, 8).astype(np.float32)
    full = augment.clouds(lattice, markers, keep, angle, False)
    short = augment.clouds(lattice, markers[:5], keep[:5], angle[:5], False)
    assert short.shape == (5, *full.shape[1:])
    np.testing.assert_array_equal(short, full[:5])


def test_a_probe_fitted_through_padding_keeps_its_own_class_count():
    rng = np.random.default_rng(1)
    centres = rng.normal(0, 3, (3, 4))
    y = rng.integers(0, 3, 37)
    x = centres[y] + rng.normal(0, 0.3, (37, 4))
    probe = probes.fit_linear_probe(x, y, 3)  # 37 samples -> 64 rows, 3 classes -> 8
    assert probe.w.shape == (4, 3) and probe.b.shape == (3,) and probe.num_train == 37
    p = probe.predict_proba(x)
    np.testing.assert_allclose(p.sum(axis=1), 1.0, rtol=1e-5)
    assert (probe.predict(x) == y).mean() == 1.0
