"""Linear probes and the regression head on synthetic frozen features."""

import numpy as np
import pytest

from fgcltp_jax.data import labels as labels_lib
from fgcltp_jax.objects import vocab
from fgcltp_jax.data.targets import targets_from_labels
from fgcltp_jax.eval import bootstrap, probes, regression

IMAGE = (64, 80)  # (H, W)
D = 96  # > the ~75 latent columns, so the map is injective


def _labels(n, rng):
    """Label fields in the conventions of data.labels, with some invalid entries."""
    depth_cls = rng.integers(0, 4, n)
    edges = np.array([0.05, *labels_lib.DEPTH_CUTS_MM, 3.5])
    depth = rng.uniform(edges[depth_cls] + 0.02, edges[depth_cls + 1] - 0.02)
    area_cls = rng.integers(0, 4, n)
    aedges = np.array([0.005, *labels_lib.AREA_CUTS, 0.3])
    area = rng.uniform(aedges[area_cls] + 0.002, aedges[area_cls + 1] - 0.002)
    region = rng.integers(0, 9, n)
    row, col = region // 3, region % 3
    h, w = IMAGE
    u = (col + rng.uniform(0.05, 0.95, n)) * w / 3
    v = (row + rng.uniform(0.05, 0.95, n)) * h / 3
    position_valid = rng.random(n) > 0.1
    axis = rng.uniform(0, 180, n)
    axis_valid = rng.random(n) > 0.2
    sector = rng.integers(0, 8, n)
    slide = np.mod(sector * 45 + rng.uniform(-20, 20, n), 360)
    slide_valid = rng.random(n) > 0.2
    twist_valid = rng.random(n) > 0.3
    twist = np.where(rng.random(n) > 0.5, 1, -1)
    sample = {
        "depth": depth.astype(np.float32), "area": area.astype(np.float32),
        "position_px": np.where(position_valid[:, None], np.stack([u, v], -1), np.nan).astype(np.float32),
        "position_region": np.where(position_valid, region, -1), "position_valid": position_valid,
        "axis_deg": np.where(axis_valid, axis, np.nan).astype(np.float32), "axis_valid": axis_valid,
        "slide_deg": np.where(slide_valid, slide, np.nan).astype(np.float32), "slide_valid": slide_valid,
        "twist_sign": np.where(twist_valid, twist, 0), "twist_valid": twist_valid,
        "shape": np.where(position_valid, rng.integers(0, len(labels_lib.SHAPE_CLASSES), n), -1), "shape_valid": position_valid,
        "object_class": rng.integers(0, len(vocab.SHAPE_CLASSES), n), "texture": rng.integers(0, 7, n),
        "texture_valid": rng.random(n) > 0.2,
    }
    sample["targets"], sample["target_valid"] = targets_from_labels(sample, IMAGE)
    return sample


def _linear_features(sample, mix_seed=123, noise=0.002, rng=None, onehots=True):
    """Features = a fixed random linear map of (class one-hots, normalised targets) + noise."""
    parts = []
    for task, (y, valid, names) in (labels_lib.classes(sample).items() if onehots else ()):
        onehot = np.zeros((y.shape[0], len(names)))
        onehot[valid, y[valid]] = 1.0
        parts.append(onehot)
    parts.append(np.where(sample["target_valid"], sample["targets"], 0.5))
    z = np.concatenate(parts, axis=1)
    mix = np.random.default_rng(mix_seed).normal(size=(z.shape[1], D)) / np.sqrt(z.shape[1])
    rng = rng or np.random.default_rng(0)
    return (z @ mix + noise * rng.normal(size=(z.shape[0], D))).astype(np.float32)


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(0)
    train, test = _labels(1200, rng), _labels(400, rng)
    train["features"] = _linear_features(train, rng=rng)
    test["features"] = _linear_features(test, rng=rng)
    return train, test


def test_probes_linear_features_high_accuracy(data):
    train, test = data
    result = probes.probe_all(train, test)
    for task in ("shape", "texture", "depth", "area", "position", "slide", "twist", "object"):
        r = result[task]
        assert not r["skipped"], (task, r)
        assert r["accuracy"] > 0.95, (task, r["accuracy"])
        c = len(r["classes"])
        assert r["confusion"].shape == (c, c) and r["confusion"].sum() == r["num_test"]
    assert result["average"]["accuracy"] > 0.95
    assert set(result["average"]["tasks"]) == {"shape", "texture", "depth", "area", "position", "slide", "twist", "object"}
    assert result["shape"]["num_test"] == int(test["shape_valid"].sum()) < len(test["shape"])
    # valid samples only
    assert result["twist"]["num_test"] == int(test["twist_valid"].sum())
    assert result["twist"]["num_train"] == int(train["twist_valid"].sum())
    assert isinstance(result["_probes"]["depth"], probes.LinearProbe)


def test_probe_random_features_near_chance():
    rng = np.random.default_rng(1)
    train, test = _labels(600, rng), _labels(600, rng)
    train["features"] = rng.normal(size=(600, D)).astype(np.float32)
    test["features"] = rng.normal(size=(600, D)).astype(np.float32)
    result = probes.probe_all(train, test, tasks=["depth", "twist"])
    assert abs(result["depth"]["accuracy"] - 0.25) < 0.08
    assert abs(result["twist"]["accuracy"] - 0.5) < 0.1
    assert set(result) == {"depth", "twist", "average", "_probes"}


def test_probe_skips_invalid_and_single_class_tasks(data):
    train, test = data
    train = dict(train, twist_valid=np.zeros_like(train["twist_valid"]))  # all-invalid in train
    test = dict(test, slide_valid=np.zeros_like(test["slide_valid"]))  # no valid test sample
    train["shape"] = np.where(train["shape_valid"], 0, -1)  # a single class present
    result = probes.probe_all(train, test, tasks=["twist", "slide", "shape", "depth"])
    for task in ("twist", "slide", "shape"):
        assert result[task]["skipped"] and result[task]["reason"], task
    assert result["slide"]["num_test"] == 0
    assert result["average"]["tasks"] == ("depth",)
    assert result["average"]["accuracy"] == result["depth"]["accuracy"]


def test_probe_predict_proba_and_determinism(data):
    train, _ = data
    y, valid, names = labels_lib.classes(train)["depth"]
    a = probes.fit_linear_probe(train["features"], y, len(names), seed=3)
    b = probes.fit_linear_probe(train["features"], y, len(names), seed=3)
    np.testing.assert_array_equal(a.w, b.w)
    p = a.predict_proba(train["features"][:10])
    assert p.shape == (10, 4)
    np.testing.assert_allclose(p.sum(-1), 1.0, rtol=1e-5)
    np.testing.assert_array_equal(p.argmax(-1), a.predict(train["features"][:10]))


def test_apply_probes_across_domains(data):
    train, test = data
    fitted = probes.fit_probes(train, tasks=["depth", "area"])
    # another "sensor": same label structure, features through the same map, shifted statistics are not refitted
    other = dict(test, features=test["features"].copy())
    res = probes.apply_probes(fitted, other)
    same = probes.evaluate_probes(fitted, test)
    assert res["depth"]["accuracy"] == same["depth"]["accuracy"] > 0.95
    # a probe stores the train statistics: shifting the test features changes its predictions
    shifted = dict(test, features=test["features"] + 5.0)
    assert probes.apply_probes(fitted, shifted)["depth"]["accuracy"] < same["depth"]["accuracy"]


def test_circular_error_examples():
    assert regression.circular_error(179.0, 1.0, 180.0) == pytest.approx(2 / 90)
    assert regression.circular_error(1.0, 179.0, 180.0) == pytest.approx(2 / 90)
    assert regression.circular_error(359.0, 1.0, 360.0) == pytest.approx(2 / 180)
    assert regression.circular_error(90.0, 0.0, 180.0) == pytest.approx(1.0)
    assert regression.circular_error(180.0, 0.0, 360.0) == pytest.approx(1.0)
    assert regression.circular_mean([179.0, 1.0], 180.0) == pytest.approx(0.0, abs=1e-9) or \
        regression.circular_mean([179.0, 1.0], 180.0) == pytest.approx(180.0)


def test_regression_metrics_on_exact_and_masked_predictions(data):
    _, test = data
    t, v = test["targets"], test["target_valid"]
    exact = regression.regression_metrics(t, t, v)
    for q in regression.QUANTITIES:
        assert exact[q]["mae"] == pytest.approx(0.0, abs=1e-6) and exact[q]["r2"] == pytest.approx(1.0, abs=1e-6), q
    # garbage in invalid entries changes nothing
    noisy = np.where(v, t, np.random.default_rng(0).random(t.shape))
    again = regression.regression_metrics(noisy, t, v)
    assert again["axis"]["mae"] == pytest.approx(0.0, abs=1e-6)
    assert again["axis"]["n"] == int(test["axis_valid"].sum())
    assert again["position"]["truth"].shape == (int(test["position_valid"].sum()), 2)
    # all invalid: n = 0 and NaN metrics, no crash; the macro average ignores it
    v2 = v.copy()
    v2[:, 4:6] = False
    r = regression.regression_metrics(t, t, v2)
    assert r["axis"]["n"] == 0 and np.isnan(r["axis"]["mae"])
    assert r["macro"]["mae"] == pytest.approx(0.0, abs=1e-6)


def test_regressor_fits_linear_features():
    rng = np.random.default_rng(5)
    train, test = _labels(1200, rng), _labels(400, rng)
    train["features"] = _linear_features(train, rng=rng, onehots=False)
    test["features"] = _linear_features(test, rng=rng, onehots=False)
    reg = regression.fit_regressor(train, steps=800, seed=0)
    res = regression.evaluate_regression(reg, test)
    for q in regression.QUANTITIES:
        assert res[q]["r2"] > 0.9, (q, res[q]["r2"])
        assert res[q]["mae"] < 0.03, (q, res[q]["mae"])
        assert res[q]["truth"].shape == res[q]["prediction"].shape
    assert res["macro"]["r2"] > 0.9
    assert 0.0 <= res["axis"]["error"].max() <= 1.0


def test_regressor_deterministic_and_minibatch(data):
    train, test = data
    a = regression.fit_regressor(train, steps=50, seed=1).predict(test["features"][:20])
    b = regression.fit_regressor(train, steps=50, seed=1).predict(test["features"][:20])
    c = regression.fit_regressor(train, steps=50, seed=2).predict(test["features"][:20])
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    assert a.shape == (20, 8) and (a >= 0).all() and (a <= 1).all()
    m = regression.fit_regressor(train, steps=50, batch_size=128, seed=1).predict(test["features"][:20])
    assert np.isfinite(m).all()


def test_regressor_targets_from_labels_when_absent(data):
    train, test = data
    bare = {k: v for k, v in train.items() if k not in ("targets", "target_valid")}
    with pytest.raises(KeyError):
        regression.fit_regressor(bare, steps=5)
    reg = regression.fit_regressor(bare, steps=5, image_size=IMAGE)
    assert np.isfinite(regression.evaluate_regression(reg, test)["macro"]["mae"])


def test_per_touch_sums_rebuild_every_metric_and_pair_by_touch(data):
    """The regression metrics rebuilt from the per-touch sums on the whole split equal the metrics
    themselves (the angles' R^2 included); the paired difference of two readouts is their difference."""
    _, test = data
    t, v = test["targets"], test["target_valid"]
    rng = np.random.default_rng(4)
    touch = np.repeat(np.arange(len(t) // 4 + 1), 4)[: len(t)]
    a, b = (np.clip(t + rng.normal(0, s, t.shape), 0, 1) for s in (0.05, 0.1))
    got_a, got_b = (regression.regression_metrics(p, t, v, touch=touch) for p in (a, b))
    for metric in ("mae", "rmse", "r2"):
        stat = regression.touch_statistic(metric)
        for q in regression.QUANTITIES:
            sums = {k: np.asarray(x, float)[None] for k, x in got_a[q]["by_touch"].items() if k != "touch"}
            assert stat(q, {k: x.sum(axis=1) for k, x in sums.items()}) == pytest.approx(got_a[q][metric], rel=1e-9), (metric, q)
        diff = bootstrap.paired_difference([{q: got_b[q]["by_touch"] for q in regression.QUANTITIES}],
                                           [{q: got_a[q]["by_touch"] for q in regression.QUANTITIES}],
                                           regression.QUANTITIES, averages={"macro": regression.QUANTITIES}, statistic=stat, draws=200)
        assert diff["macro"]["mean"] == pytest.approx(got_b["macro"][metric] - got_a["macro"][metric], rel=1e-9)
    assert diff["depth"]["apart"] and diff["depth"]["high"] < 0  # more noise, lower R^2
    with pytest.raises(ValueError, match="touch must be"):
        regression.regression_metrics(a, t, v, touch=touch[:5])
    with pytest.raises(ValueError, match="unknown metric"):
        regression.touch_statistic("mape")


def test_probes_fitted_together_are_the_probes_fitted_alone(data):
    """``fit_linear_probes`` fits every task in one program, each on its own valid rows with its own
    standardisation folded into its weights: each probe is the one ``fit_linear_probe`` fits on those rows."""
    train, test = data
    per_task = labels_lib.classes(train)
    tasks = ["depth", "slide", "twist"]  # different valid rows and class counts (4, 8, 2)
    together = probes.fit_linear_probes(train["features"], [(per_task[t][0], per_task[t][1], len(per_task[t][2])) for t in tasks], seed=5)
    for task, probe in zip(tasks, together):
        y, valid, names = per_task[task]
        alone = probes.fit_linear_probe(train["features"][valid], y[valid], len(names), seed=5)
        assert probe.w.shape == alone.w.shape and probe.num_train == alone.num_train == valid.sum()
        np.testing.assert_allclose(probe.mean, alone.mean, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(probe.std, alone.std, rtol=1e-4)
        np.testing.assert_allclose(probe.w, alone.w, rtol=0.02, atol=2e-3)  # 300 adam steps from float-level differences
        assert (probe.predict(test["features"]) == alone.predict(test["features"])).mean() > 0.99
    with pytest.raises(ValueError, match="task 1 has no valid sample"):
        probes.fit_linear_probes(train["features"], [(per_task["depth"][0], per_task["depth"][1], 4),
                                                     (per_task["depth"][0], np.zeros(len(train["features"]), bool), 4)])
    with pytest.raises(ValueError, match=r"classes must lie in \[0, 2\)"):
        probes.fit_linear_probes(train["features"], [(per_task["depth"][0], per_task["depth"][1], 2)])


def test_draws_fitted_together_are_the_draws_fitted_alone(data):
    """``fit_probes_many`` and ``fit_regressors`` fit several draws of a split (different rows, and a task
    with fewer than two classes in one draw) by one program: each draw as ``fit_probes`` / ``fit_regressor``."""
    train, test = data
    rng = np.random.default_rng(7)
    draws = [{k: v[rows] for k, v in train.items()} for rows in (rng.choice(len(train["depth"]), 300, replace=False),
                                                                  rng.choice(len(train["depth"]), 700, replace=False))]
    draws[0]["twist_sign"] = np.where(draws[0]["twist_valid"], 1, 0)  # one class present: skipped in that draw alone
    together = probes.fit_probes_many(draws, tasks=["depth", "twist"])
    for draw, fitted in zip(draws, together):
        alone = probes.fit_probes(draw, tasks=["depth", "twist"])
        assert list(fitted) == list(alone) == ["depth", "twist"]
        for task in fitted:
            assert type(fitted[task]) is type(alone[task]), task
            if isinstance(alone[task], probes.LinearProbe):
                np.testing.assert_allclose(fitted[task].w, alone[task].w, rtol=0.02, atol=2e-3)
                assert (fitted[task].predict(test["features"]) == alone[task].predict(test["features"])).mean() > 0.99
    assert isinstance(together[0]["twist"], probes.Skipped) and isinstance(together[1]["twist"], probes.LinearProbe)
    mlps = regression.fit_regressors(draws, seeds=[3, 4], steps=60)
    for draw, seed, mlp in zip(draws, (3, 4), mlps):
        alone = regression.fit_regressor(draw, steps=60, seed=seed)
        np.testing.assert_array_equal(mlp.mean, alone.mean)
        np.testing.assert_allclose(mlp.predict(test["features"]), alone.predict(test["features"]), atol=1e-4)
    with pytest.raises(ValueError, match="2 training sets and 1 seeds"):
        regression.fit_regressors(draws, seeds=[3])


def _figures(result, prefix=""):
    """``{path: number}`` of a result's floats (the per-touch sums and sample arrays left out)."""
    out = {}
    for key, value in result.items():
        if key in ("by_touch", "truth", "prediction", "error", "confusion"):
            continue
        if isinstance(value, dict):
            out.update(_figures(value, f"{prefix}{key}/"))
        elif isinstance(value, list) and value and isinstance(value[0], dict):
            for i, item in enumerate(value):
                out.update(_figures(item, f"{prefix}{key}/{i}/"))
        elif isinstance(value, (float, np.floating)) and np.isfinite(value):
            out[prefix + key] = float(value)
    return out


def test_a_variants_seeds_evaluated_together_are_each_seed_alone():
    """Every readout's ``run_many`` (all of a variant's seed rows fitted by one program) gives each row what
    its ``run`` gives, and the rows stay apart (each seed's encoder its own features)."""
    from fgcltp_jax import eval as registry

    rng = np.random.default_rng(1)
    train, test = _labels(400, rng), _labels(160, rng)  # small: every readout fits each row twice
    touch = {"train": np.arange(len(train["depth"])) // 4, "test": np.arange(len(test["depth"])) // 4}

    def row(k):
        rng = np.random.default_rng(100 + k)
        split = lambda name, s: {**s, "touch": touch[name], "features": _linear_features(s, mix_seed=200 + k, noise=0.4, rng=rng)}  # noqa: E731
        return registry.Inputs(features={(d, name): split(name, s) for d in ("gelstereo2", "gelstereo2_proxy", "dmtac")
                                         for name, s in (("train", train), ("test", test))}, seed=3)

    rows = [row(k) for k in range(2)]
    # label efficiency's rows together: tests/test_label_efficiency.py (its evaluator passes the rows on)
    for name, tolerance in (("probes", 0.01), ("regression", 0.02), ("transfer", 0.01), ("fine_probes", 0.01)):
        evaluator = registry.get(name)
        together = evaluator.run_many(rows)
        alone = [evaluator.run(one) for one in rows]
        assert len(together) == 2
        for many, one in zip(together, alone):
            a, b = _figures(many), _figures(one)
            assert set(a) == set(b) and a, name
            worst = max(abs(a[k] - b[k]) for k in a)
            assert worst <= tolerance, (name, worst)
        # another row's result is farther than float-level noise: the rows are not mixed
        first, second = _figures(alone[0]), _figures(alone[1])
        assert max(abs(first[k] - second[k]) for k in first if k in second) > 2 * tolerance, name
