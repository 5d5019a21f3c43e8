"""The ridge readout beside the regression MLP: exact on planted linear targets, its penalty the
generalised cross-validation minimum, masked targets fitted on their valid samples only."""

import numpy as np
import pytest

from fgcltp_jax.data.targets import NUM_TARGETS
from fgcltp_jax.eval import regression


def planted(n, d=12, seed=0, noise=0.0):
    r = np.random.default_rng(seed)
    x = r.normal(size=(n, d))
    w = r.normal(size=(d, NUM_TARGETS)) * 0.02
    t = np.clip(0.5 + x @ w + noise * r.normal(size=(n, NUM_TARGETS)), 0.0, 1.0)
    return {"features": x.astype(np.float32), "targets": t.astype(np.float32), "target_valid": np.ones((n, NUM_TARGETS), bool)}


def test_ridge_recovers_planted_linear_targets_exactly():
    train = planted(600)
    ridge = regression.fit_ridge(train)
    # noiseless: GCV takes the smallest penalty, and the fit is the least-squares one
    assert ridge.alphas[0] == min(regression.RIDGE_ALPHAS)
    np.testing.assert_allclose(ridge.predict(train["features"]), train["targets"], atol=2e-3)
    assert regression.evaluate_regression(ridge, train)["depth"]["r2"] > 0.999
    with pytest.raises(ValueError, match="ridge readout expects features"):
        ridge.predict(np.zeros((3, 5)))
    with pytest.raises(ValueError, match="alphas must be positive"):
        regression.fit_ridge(train, alphas=(0.0,))


def test_ridge_penalty_is_the_gcv_minimum_and_weights_solve_the_normal_equations():
    train = planted(80, d=30, seed=3, noise=0.05)
    alphas = tuple(np.logspace(-4, 1, 11))
    ridge = regression.fit_ridge(train, alphas=alphas)
    x = np.asarray(train["features"], np.float64)
    xs = (x - x.mean(0)) / x.std(0)
    xc = xs - xs.mean(0)
    n = x.shape[0]
    for k in (0, 3):
        t = train["targets"][:, k].astype(np.float64)
        tc = t - t.mean()

        def gcv(a, tc=tc):
            hat = xc @ np.linalg.solve(xc.T @ xc + a * n * np.eye(x.shape[1]), xc.T)
            return n * np.sum((tc - hat @ tc) ** 2) / (n - np.trace(hat)) ** 2

        best = alphas[int(np.argmin([gcv(a) for a in alphas]))]
        assert ridge.alphas[k] == pytest.approx(best)
        w = np.linalg.solve(xc.T @ xc + best * n * np.eye(x.shape[1]), xc.T @ tc)
        np.testing.assert_allclose(ridge.weights[:, k], w, rtol=1e-4, atol=1e-6)


def test_ridge_fits_each_target_on_its_valid_samples():
    train = planted(300, seed=4)
    valid = train["target_valid"].copy()
    valid[::2, 2] = False
    poisoned = train["targets"].copy()
    poisoned[::2, 2] = 1.0  # values behind the mask must not move the fit
    masked = regression.fit_ridge({**train, "targets": poisoned, "target_valid": valid})
    np.testing.assert_allclose(masked.predict(train["features"])[:, 2], train["targets"][:, 2], atol=2e-3)
    unmasked = regression.fit_ridge({**train, "targets": poisoned})
    assert np.abs(unmasked.predict(train["features"])[:, 2] - train["targets"][:, 2]).max() > 0.1
    none = valid.copy()
    none[:, 5] = False
    assert regression.fit_ridge({**train, "target_valid": none}).bias[5] == pytest.approx(0.5)


def test_targets_that_share_their_valid_samples_fit_as_each_alone():
    """Targets valid on the same samples share one decomposition of their features: each column's fit
    equals its fit when it is the only valid target."""
    train = planted(200, seed=5, noise=0.05)
    valid = train["target_valid"].copy()
    valid[::3, 2:4] = False  # a pair with its own samples
    valid[1::4, 6:] = False  # another pair
    together = regression.fit_ridge({**train, "target_valid": valid})
    for k in range(NUM_TARGETS):
        alone = valid.copy()
        alone[:, [j for j in range(NUM_TARGETS) if j != k]] = False
        single = regression.fit_ridge({**train, "target_valid": alone})
        np.testing.assert_allclose(together.weights[:, k], single.weights[:, k], rtol=1e-10, atol=1e-12)
        assert together.bias[k] == pytest.approx(single.bias[k], rel=1e-10) and together.alphas[k] == single.alphas[k]
