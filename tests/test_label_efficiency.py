"""Readouts on a share of the training labels: whole touches drawn, the same draws for every variant."""

import numpy as np
import pytest

from fgcltp_jax.eval.label_efficiency import label_efficiency, label_efficiency_many, sample_touches
from tests.test_probes_regression import _figures, _labels, _linear_features


def test_touches_are_drawn_whole_and_reproducibly():
    touch = np.repeat(np.arange(200), 6)
    mask = sample_touches(touch, 0.1, np.random.default_rng([0, 1]))
    drawn = np.unique(touch[mask])
    assert drawn.size == 20 and mask.sum() == 120  # every frame of a drawn touch, none of the others
    np.testing.assert_array_equal(mask, sample_touches(touch, 0.1, np.random.default_rng([0, 1])))
    assert not np.array_equal(mask, sample_touches(touch, 0.1, np.random.default_rng([0, 2])))
    assert sample_touches(touch, 0.001, np.random.default_rng(0)).sum() == 12  # at least two touches
    with pytest.raises(ValueError, match="share"):
        sample_touches(touch, 0.0, np.random.default_rng(0))
    with pytest.raises(ValueError, match="at least 2 training touches"):
        sample_touches(np.zeros(5), 0.5, np.random.default_rng(0))


def test_label_efficiency_pairs_draws_and_more_labels_read_better():
    rng = np.random.default_rng(0)
    train, test = _labels(800, rng), _labels(200, rng)
    train["features"], test["features"] = _linear_features(train, rng=rng, noise=0.3), _linear_features(test, rng=rng, noise=0.3)
    train["touch"] = np.repeat(np.arange(200), 4)
    kwargs = {"tasks": ("depth", "area", "shape"), "quantities": ("depth", "area"), "shares": (0.03, 0.5), "draws": 2, "seed": 7}
    result = label_efficiency(train, test, **kwargs)
    assert set(result) == {"0.03", "0.5"} and len(result["0.5"]["draws"]) == 2
    assert [d["touches"] for d in result["0.03"]["draws"]] == [6, 6]
    for key in ("probe_average", "quantity_average", "mlp_r2", "ridge_r2"):
        assert result["0.5"][key]["mean"] > result["0.03"][key]["mean"], key
    # another variant's features, the same touches drawn: the frame counts pair exactly
    other = {**train, "features": train["features"][:, ::-1].copy()}
    again = label_efficiency(other, test, **kwargs)
    assert [d["frames"] for d in again["0.03"]["draws"]] == [d["frames"] for d in result["0.03"]["draws"]]
    # two seeds' rows fitted together (one probe and one MLP program a share): each as it is alone
    many = {k: v for k, v in kwargs.items() if k != "seed"}
    for together, alone in zip(label_efficiency_many([train, other], [test, test], seeds=[7, 7], **many), (result, again), strict=True):
        a, b = _figures(together), _figures(alone)
        assert set(a) == set(b) and max(abs(a[k] - b[k]) for k in a) < 0.03
    with pytest.raises(ValueError, match="2 training splits, 1 test splits and 2 seeds"):
        label_efficiency_many([train, other], [test], seeds=[7, 7], **many)
    # the registered evaluator's table reads the means
    from fgcltp_jax import eval as registry

    (table,) = registry.get("label_efficiency").tables({"fgcltp": result})
    assert table.header[1] == "probe avg @3%" and table.rows[0][1] == pytest.approx(result["0.03"]["probe_average"]["mean"])
    with pytest.raises(KeyError, match="touch"):
        label_efficiency({k: v for k, v in train.items() if k != "touch"}, test, **kwargs)
