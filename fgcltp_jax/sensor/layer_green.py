"""Surface compliance of an elastic layer bonded to a rigid base, in Fourier space and on a grid.

The gel of a vision-based tactile sensor is a soft layer of thickness ``h`` glued to a stiff acrylic
backing. Its surface response to a traction ``t = (tau_x, tau_y, p)`` is a convolution,
``u = K * t``, whose Fourier transform ``C(k)`` we compute exactly for the layer (not a half-space):

* For a wave vector ``k`` (magnitude ``q``, direction ``k_hat``) the problem splits into an in-plane
  mode (displacement along ``k_hat`` and normal to the surface) and an anti-plane mode (displacement
  across ``k_hat``). The anti-plane compliance is ``tanh(q h) / (G q)``.
* The in-plane mode is a 4-state linear ODE in depth (two displacements, two tractions). We integrate
  it with a matrix exponential from the free surface to the bonded base and impose ``u = 0`` there.
  In the variable ``eta = q h`` the answer is ``C(q) = (h / G) f(eta)`` with ``f`` depending on the
  Poisson ratio alone, so one table of ``f`` serves every grid.
* Above ``eta = 12`` the layer is indistinguishable from a half-space (corrections ~ eta^2 e^-2eta);
  there we use the closed half-space values.

Signs: ``z`` here points into the gel; ``p > 0`` pushes into it and ``u_n > 0`` is indentation.

The grid kernels follow the DC-FFT recipe (Liu, Wang & Liu 2000): real-space influence coefficients
of uniform tractions over square cells (observed as cell averages, which makes the alias sum converge
fast), cut to offsets within the face and embedded in a grid twice the face's size, so that the
FFT convolution is linear, not periodic.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import scipy.fft
import scipy.linalg

_ETA_MAX = 12.0
_ETA_TABLE = np.concatenate([[0.0], np.geomspace(1e-4, 1e-2, 60)[:-1], np.linspace(1e-2, _ETA_MAX, 4000)])


@dataclasses.dataclass(frozen=True)
class Compliance1D:
    """Dimensionless compliance ``f(eta)`` of a bonded layer: ``C(q) = (h / G) * f(q h)``.

    ``ll``: in-plane tangential (along k), ``tt``: across k, ``nn``: normal, ``ln``: the imaginary
    coupling ``C_Ln / i`` (tangential displacement along k per unit pressure). ``C_nL = -C_Ln``.
    """

    eta: np.ndarray
    ll: np.ndarray
    tt: np.ndarray
    nn: np.ndarray
    ln: np.ndarray
    poisson: float

    def half_space(self) -> tuple[float, float, float, float]:
        """Limits of ``eta * f`` for a half-space (eta -> infinity)."""
        nu = self.poisson
        return 1.0 - nu, 1.0, 1.0 - nu, (1.0 - 2.0 * nu) / 2.0

    def __call__(self, eta: np.ndarray) -> tuple[np.ndarray, ...]:
        """``(f_ll, f_tt, f_nn, f_ln)`` at ``eta`` (any shape, >= 0)."""
        eta = np.asarray(eta, dtype=np.float64)
        near = eta <= _ETA_MAX
        x = eta[near]  # only these need the table: beyond it the half-space limit holds (most of a thick layer's modes)
        safe = np.where(near, 1.0, eta)
        out = []
        for table, limit in zip((self.ll, self.tt, self.nn, self.ln), self.half_space()):
            value = np.array(limit / safe)  # a 0-d array for a scalar eta, assignable as the rest
            value[near] = np.interp(x, self.eta, table)
            out.append(value)
        return tuple(out)


def _inplane_matrix(nu: float) -> np.ndarray:
    """d/d(zeta) of the state [U, W, Tx/(Gq), Tz/(Gq)] for one in-plane Fourier mode (zeta = q z)."""
    a = 2.0 * nu / (1.0 - 2.0 * nu)  # lambda / G
    b = a + 2.0  # (lambda + 2G) / G
    return np.array(
        [
            [0.0, -1j, 1.0, 0.0],
            [-1j * a / b, 0.0, 0.0, 1.0 / b],
            [b - a * a / b, 0.0, 0.0, -1j * a / b],
            [0.0, 0.0, -1j, 0.0],
        ],
        dtype=np.complex128,
    )


@functools.lru_cache(maxsize=16)
def layer_compliance(poisson: float) -> Compliance1D:
    """Tabulate ``f(eta)`` for a layer of Poisson ratio ``poisson`` bonded to a rigid base."""
    if not 0.0 <= poisson < 0.5:
        raise ValueError(f"Poisson ratio must lie in [0, 0.5), got {poisson}")
    a_mat = _inplane_matrix(poisson)
    eta = _ETA_TABLE[1:]
    phi = scipy.linalg.expm(a_mat[None] * eta[:, None, None])  # (n, 4, 4), batched
    # Surface tractions T(0) = -(tau, p) / (G q); bonded base: [U, W](eta) = 0.
    c_hat = np.linalg.solve(phi[:, :2, :2], phi[:, :2, 2:])  # u0 = c_hat @ (tau, p) / (G q)
    ll = c_hat[:, 0, 0].real / eta
    nn = c_hat[:, 1, 1].real / eta
    ln = (c_hat[:, 0, 1] / 1j).real / eta
    tt = np.tanh(eta) / eta
    # eta -> 0: a thin layer in simple shear / uniaxial strain: h/G and h/(lambda+2G); no coupling.
    b = 2.0 * poisson / (1.0 - 2.0 * poisson) + 2.0
    return Compliance1D(
        eta=_ETA_TABLE,
        ll=np.concatenate([[1.0], ll]),
        tt=np.concatenate([[1.0], tt]),
        nn=np.concatenate([[1.0 / b], nn]),
        ln=np.concatenate([[0.0], ln]),
        poisson=float(poisson),
    )


@dataclasses.dataclass(frozen=True)
class GridKernels:
    """rfft2 of the linear-convolution kernels on a (2 ny, 2 nx) grid, in mm per MPa.

    ``xx, xy, yy`` map tangential traction to tangential displacement, ``nn`` pressure to indentation,
    ``xn, yn`` pressure to tangential displacement (the lateral bulge); by reciprocity the tangential
    tractions move the surface normally by ``-xn`` and ``-yn``. ``lipschitz_t`` bounds the operator
    norm of the tangential block (step size of the tangential solver).
    """

    xx: np.ndarray
    xy: np.ndarray
    yy: np.ndarray
    nn: np.ndarray
    xn: np.ndarray
    yn: np.ndarray
    lipschitz_t: float
    lipschitz_n: float


def _fold(compliance: Compliance1D, kx, ky, dx, h, g_shear, aliases):
    """Fourier kernels times the cell factor S(k)^2, summed over the grid's aliases."""
    acc = {name: np.zeros(np.broadcast_shapes(kx.shape, ky.shape)) for name in ("xx", "xy", "yy", "nn", "xn", "yn")}
    period = 2.0 * np.pi / dx
    for ax in range(-aliases, aliases + 1):
        for ay in range(-aliases, aliases + 1):
            qx = kx + ax * period
            qy = ky + ay * period
            q = np.hypot(qx, qy)
            s2 = (np.sinc(qx * dx / (2 * np.pi)) * np.sinc(qy * dx / (2 * np.pi))) ** 2
            f_ll, f_tt, f_nn, f_ln = compliance(q * h)
            safe = np.where(q > 0, q, 1.0)
            ux, uy = np.where(q > 0, qx / safe, 0.0), np.where(q > 0, qy / safe, 0.0)
            scale = h / g_shear * s2
            acc["xx"] = acc["xx"] + scale * (f_ll * ux * ux + f_tt * (1 - ux * ux))
            acc["yy"] = acc["yy"] + scale * (f_ll * uy * uy + f_tt * (1 - uy * uy))
            acc["xy"] = acc["xy"] + scale * (f_ll - f_tt) * ux * uy
            acc["nn"] = acc["nn"] + scale * f_nn
            # Imaginary parts (odd kernels): store the coefficient of i.
            acc["xn"] = acc["xn"] + scale * f_ln * ux
            acc["yn"] = acc["yn"] + scale * f_ln * uy
    return acc


@functools.lru_cache(maxsize=16)
def grid_kernels(
    ny: int, nx: int, dx: float, thickness: float, young: float, poisson: float, aliases: int = 2
) -> GridKernels:
    """Influence kernels of an (ny, nx) grid of square cells of side ``dx`` (mm) on a bonded layer."""
    if thickness <= 0 or young <= 0 or dx <= 0:
        raise ValueError(f"thickness, Young's modulus and cell size must be > 0, got {thickness}, {young}, {dx}")
    g_shear = young / (2.0 * (1.0 + poisson))
    compliance = layer_compliance(float(poisson))
    # A periodic grid large enough that the kernel's images (decaying over ~h) do not reach the face.
    nb_y = scipy.fft.next_fast_len(2 * ny + int(np.ceil(10 * thickness / dx)))
    nb_x = scipy.fft.next_fast_len(2 * nx + int(np.ceil(10 * thickness / dx)))
    kx = 2 * np.pi * np.fft.fftfreq(nb_x, dx)[None, :]
    ky = 2 * np.pi * np.fft.fftfreq(nb_y, dx)[:, None]
    folded = _fold(compliance, kx, ky, dx, thickness, g_shear, aliases)
    real = {}
    for name, spectrum in folded.items():
        if name in ("xn", "yn"):
            real[name] = np.fft.ifft2(1j * spectrum).real
        else:
            real[name] = np.fft.ifft2(spectrum).real
    # Keep offsets -(n-1)..(n-1) and embed them, wrapped, in a (2ny, 2nx) grid.
    iy = np.r_[0:ny, -ny:0] % nb_y
    ix = np.r_[0:nx, -nx:0] % nb_x
    spectra = {}
    for name, kernel in real.items():
        window = kernel[np.ix_(iy, ix)].copy()
        window[ny, :] = 0.0  # offset -ny is outside the face: never used, keep it exact zero
        window[:, nx] = 0.0
        spectra[name] = np.fft.rfft2(window)
    # Operator-norm bounds of the (symmetric) tangential block and of the normal kernel.
    a, b, d = spectra["xx"].real, spectra["xy"].real, spectra["yy"].real
    lam_max = 0.5 * (a + d) + np.sqrt(0.25 * (a - d) ** 2 + b * b)
    return GridKernels(
        **spectra,
        lipschitz_t=float(lam_max.max()),
        lipschitz_n=float(np.abs(spectra["nn"]).max()),
    )
