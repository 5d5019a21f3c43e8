"""The bonded-layer compliance against closed-form limits."""

import numpy as np
import pytest

from fgcltp_jax.sensor import layer_green


@pytest.mark.parametrize("nu", [0.0, 0.3, 0.47, 0.49])
def test_thick_layer_is_a_half_space(nu):
    c = layer_green.layer_compliance(nu)
    eta = np.array([11.5, 11.9])
    f_ll, f_tt, f_nn, f_ln = c(eta)
    # Half-space (Johnson, Contact Mechanics 3.2): C = (1 - nu)/(G q) normal and longitudinal,
    # 1/(G q) transverse, (1 - 2 nu)/(2 G q) coupling.
    np.testing.assert_allclose(eta * f_nn, 1 - nu, rtol=1e-6)
    np.testing.assert_allclose(eta * f_ll, 1 - nu, rtol=1e-6)
    np.testing.assert_allclose(eta * f_tt, 1.0, rtol=1e-6)
    np.testing.assert_allclose(eta * f_ln, (1 - 2 * nu) / 2, rtol=1e-5, atol=1e-9)


@pytest.mark.parametrize("nu", [0.0, 0.3, 0.47])
def test_thin_layer_limit(nu):
    # eta -> 0: simple shear (h/G) and confined compression (h/(lambda + 2G)), no coupling.
    c = layer_green.layer_compliance(nu)
    f_ll, f_tt, f_nn, f_ln = c(np.array([1e-3]))
    lam_over_g = 2 * nu / (1 - 2 * nu)
    np.testing.assert_allclose(f_ll, 1.0, rtol=1e-3)
    np.testing.assert_allclose(f_tt, 1.0, rtol=1e-3)
    np.testing.assert_allclose(f_nn, 1.0 / (lam_over_g + 2), rtol=1e-3)
    assert abs(f_ln[0]) < 1e-2


def test_layer_is_stiffer_than_half_space():
    c = layer_green.layer_compliance(0.47)
    eta = np.linspace(0.05, 6.0, 50)
    f_ll, f_tt, f_nn, _ = c(eta)
    assert np.all(eta * f_nn <= 0.53 + 1e-9) and np.all(eta * f_tt <= 1.0 + 1e-9)


def test_grid_kernels_symmetry_and_sign():
    k = layer_green.grid_kernels(16, 16, 0.5, 30.0, 0.25, 0.3)
    real = {name: np.fft.irfft2(getattr(k, name), s=(32, 32)) for name in ("nn", "xx", "xn")}
    nn = real["nn"]
    # Even kernels: K(x) = K(-x); the self coefficient is the largest.
    np.testing.assert_allclose(nn[1, 3], nn[-1, -3], rtol=1e-9)
    assert nn[0, 0] == nn.max()
    # On a thick layer a normal load pulls nearby surface points towards it (half-space behaviour).
    assert real["xn"][0, 2] < 0 < real["xn"][0, -2]


def test_rejects_bad_material():
    with pytest.raises(ValueError, match="Poisson"):
        layer_green.layer_compliance(0.5)
    with pytest.raises(ValueError, match="thickness"):
        layer_green.grid_kernels(16, 16, 0.5, -1.0, 0.25, 0.3)
