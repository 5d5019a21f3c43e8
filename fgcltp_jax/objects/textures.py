"""Surface textures embossed on an object's geometry as a normal displacement field.

A texture is not baked into the mesh: the mesh stays coarse (and watertight), and the relief is added
where the sensor samples the surface (``objects.surface``), so a 0.1 mm rib costs nothing until it is
touched. ``displacement`` gives the offset along the outward normal (mm, + out of the material) at
object-frame surface points. It is JAX (float32), pure and deterministic (``rough`` is seeded), so the
surface sampler runs it on the accelerator, vmapped over touches of different objects: a texture
enters as ``TextureParams``, arrays rather than Python branches.

Axis conventions: ``threaded`` and ``knurled`` are helical about the object z axis (through the
bounding-box centre), so parts that carry them are built with their axis along z.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from fgcltp_jax.objects.vocab import TEXTURE_CLASSES

_TWO_PI = 2.0 * np.pi
_ROUGH_TERMS = 16
_GROOVE_WIDTH = 0.22   # groove width as a fraction of the wavelength
_DOT_RADIUS = 0.35     # bump radius as a fraction of the lattice spacing


@dataclasses.dataclass(frozen=True)
class Texture:
    """A surface finish: ``kind`` in TEXTURE_CLASSES, relief ``amplitude`` (mm) and ``wavelength`` (mm).

    ``direction`` (object frame) is the axis along which ribs / grooves repeat (they run across it).
    ``unknown`` is allowed for loaded meshes whose finish is untagged; it displaces nothing, as does
    any kind with zero amplitude (a scanned mesh tagged "ribbed" already has its ribs in the geometry).
    """

    kind: str
    amplitude: float = 0.0
    wavelength: float = 1.0
    direction: tuple[float, float, float] = (1.0, 0.0, 0.0)
    seed: int = 0

    def __post_init__(self):
        if self.kind not in TEXTURE_CLASSES:
            raise ValueError(f"unknown texture kind {self.kind!r}; known: {', '.join(TEXTURE_CLASSES)}")
        if not (self.amplitude >= 0.0 and np.isfinite(self.amplitude)):
            raise ValueError(f"texture amplitude must be finite and >= 0, got {self.amplitude}")
        if not (self.wavelength > 0.0 and np.isfinite(self.wavelength)):
            raise ValueError(f"texture wavelength must be finite and > 0, got {self.wavelength}")
        d = np.asarray(self.direction, dtype=np.float64)
        n = float(np.linalg.norm(d))
        if d.shape != (3,) or not n > 0.0:
            raise ValueError(f"texture direction must be a non-zero 3-vector, got {self.direction}")
        object.__setattr__(self, "direction", tuple(float(v) for v in d / n))


SMOOTH = Texture("smooth")


@struct.dataclass
class TextureParams:
    """A ``Texture`` as arrays (stack them to give every touch of a batch its own texture)."""

    kind: jax.Array        # () int32, index into TEXTURE_CLASSES
    amplitude: jax.Array   # () mm; 0 for kinds that displace nothing
    wavelength: jax.Array  # () mm
    direction: jax.Array   # (3,) unit
    rough_k: jax.Array     # (_ROUGH_TERMS, 3) wave vectors of ``rough`` (zeros for other kinds)
    rough_phase: jax.Array  # (_ROUGH_TERMS,)
    rough_gain: jax.Array  # () scale that makes the rough sum's peak-to-peak ≈ 2 · amplitude


def _tri(u):
    """Unit triangle wave of period 1: 0 at integers, 1 at half-integers."""
    return 1.0 - 2.0 * jnp.abs(u - jnp.floor(u) - 0.5)


def _ribbed(t: TextureParams, p, n):
    s = p @ t.direction
    return t.amplitude * 0.5 * (1.0 + jnp.cos(_TWO_PI * s / t.wavelength))


def _grooved(t: TextureParams, p, n):
    # Distance (in periods) to the nearest groove centre; a raised-cosine dip keeps the edges smooth
    # (a sharp step would make the sampled surface normal-discontinuous for no physical reason).
    s = p @ t.direction / t.wavelength
    d = jnp.abs(s - jnp.round(s))
    half = 0.5 * _GROOVE_WIDTH
    return jnp.where(d < half, -t.amplitude * 0.5 * (1.0 + jnp.cos(np.pi * d / half)), 0.0)


def _knurled(t: TextureParams, p, n):
    # Diamond knurl = min of two crossed triangular ridge families (raised pyramids). Around the z axis
    # the families are helices of opposite hand with an integer number of starts (seamless at θ = ±π,
    # ~45° lead); on surfaces that do not face away from the axis (end caps, flat faces) they are two
    # straight families in the plane of the two coordinates other than the normal's dominant one.
    lam = t.wavelength
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    r = jnp.hypot(x, y)
    theta = jnp.arctan2(y, x)
    radial = jnp.abs(n[:, 0] * x + n[:, 1] * y) / jnp.maximum(r, 1e-12)
    helical = (radial >= 0.5) & (r >= lam)
    starts = jnp.maximum(1.0, jnp.round(_TWO_PI * r / lam))
    h1 = z / lam + starts * theta / _TWO_PI
    h2 = z / lam - starts * theta / _TWO_PI
    axis = jnp.argmax(jnp.abs(n), axis=1)
    c1 = jnp.take_along_axis(p, ((axis + 1) % 3)[:, None], axis=1)[:, 0]
    c2 = jnp.take_along_axis(p, ((axis + 2) % 3)[:, None], axis=1)[:, 0]
    q1 = (c1 + c2) / (np.sqrt(2.0) * lam)
    q2 = (c1 - c2) / (np.sqrt(2.0) * lam)
    u1 = jnp.where(helical, h1, q1)
    u2 = jnp.where(helical, h2, q2)
    return t.amplitude * jnp.minimum(_tri(u1), _tri(u2))


def _dotted(t: TextureParams, p, n):
    lam = t.wavelength
    d = jnp.linalg.norm(p - lam * jnp.round(p / lam), axis=1)
    rb = _DOT_RADIUS * lam
    return jnp.where(d < rb, t.amplitude * 0.5 * (1.0 + jnp.cos(np.pi * d / rb)), 0.0)


def _threaded(t: TextureParams, p, n):
    theta = jnp.arctan2(p[:, 1], p[:, 0])
    return t.amplitude * _tri(p[:, 2] / t.wavelength - theta / _TWO_PI)


def _cos_sum(p, k, phase):
    return jnp.cos(p @ k.T + phase).sum(axis=1)


def _rough(t: TextureParams, p, n):
    return t.rough_gain * _cos_sum(p, t.rough_k, t.rough_phase)


# In TEXTURE_CLASSES order; smooth and unknown displace nothing.
_BRANCHES = {
    "ribbed": _ribbed, "grooved": _grooved, "knurled": _knurled, "dotted": _dotted,
    "threaded": _threaded, "rough": _rough,
}


@functools.lru_cache(maxsize=None)
def _rough_terms(wavelength: float, amplitude: float, seed: int):
    """The seeded sinusoids and the gain that makes their peak-to-peak ≈ 2·amplitude."""
    rng = np.random.default_rng(seed)
    dirs = rng.normal(size=(_ROUGH_TERMS, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    wl = rng.uniform(0.5 * wavelength, 2.0 * wavelength, size=_ROUGH_TERMS)
    k = (dirs * (_TWO_PI / wl)[:, None]).astype(np.float32)
    phase = rng.uniform(0.0, _TWO_PI, size=_ROUGH_TERMS).astype(np.float32)
    # The peak-to-peak of a random-phase sum is measured, not bounded (the bound Σ|a| = 16 is never
    # reached), on a fixed seeded probe cloud spanning many wavelengths.
    probe = np.random.default_rng(0x5EED).uniform(-8.0 * wavelength, 8.0 * wavelength, size=(8192, 3))
    f = np.asarray(_cos_sum(jnp.asarray(probe, jnp.float32), jnp.asarray(k), jnp.asarray(phase)))
    gain = 2.0 * amplitude / max(float(f.max() - f.min()), 1e-12)
    return k, phase, np.float32(gain)


def texture_params(texture: Texture) -> TextureParams:
    """The arrays of ``texture`` (numpy, ready to stack or to pass into a jitted function)."""
    displaces = texture.kind in _BRANCHES and texture.amplitude > 0.0
    k = np.zeros((_ROUGH_TERMS, 3), np.float32)
    phase = np.zeros(_ROUGH_TERMS, np.float32)
    gain = np.float32(0.0)
    if displaces and texture.kind == "rough":
        k, phase, gain = _rough_terms(texture.wavelength, texture.amplitude, texture.seed)
    return TextureParams(
        kind=np.int32(TEXTURE_CLASSES.index(texture.kind)),
        amplitude=np.float32(texture.amplitude if displaces else 0.0),
        wavelength=np.float32(texture.wavelength),
        direction=np.asarray(texture.direction, np.float32),
        rough_k=k, rough_phase=phase, rough_gain=gain,
    )


def displacement(texture: Texture | TextureParams, points, normals) -> jax.Array:
    """(P,) mm offset along the outward normal at object-frame surface ``points`` (P, 3), float32.

    Traceable in ``TextureParams`` (every kind is evaluated and the object's own selected, which
    is what a vmap over touches of different objects does anyway)."""
    t = texture_params(texture) if isinstance(texture, Texture) else texture
    t = jax.tree.map(lambda x: jnp.asarray(x), t)
    p = jnp.asarray(points, jnp.float32).reshape(-1, 3)
    n = jnp.asarray(normals, jnp.float32).reshape(-1, 3)
    if isinstance(texture, Texture):
        fn = _BRANCHES.get(texture.kind)  # one known kind: evaluate only its own branch
        return fn(t, p, n) if fn is not None and texture.amplitude > 0.0 else jnp.zeros(len(p), jnp.float32)
    out = jnp.zeros(len(p), jnp.float32)
    for kind, fn in _BRANCHES.items():
        out = jnp.where(t.kind == TEXTURE_CLASSES.index(kind), fn(t, p, n), out)
    return out


# Spatial period that must be resolved to see each kind, as a fraction of its ``wavelength``:
#
#   kind      period        why
#   smooth    -             nothing to resolve
#   ribbed    λ             rib pitch
#   grooved   λ             groove pitch (the groove itself, ~0.22 λ wide, needs the image)
#   knurled   λ/√2          spacing of one helical ridge family measured across the ridges
#   dotted    λ             lattice spacing
#   threaded  λ             thread pitch
#   rough     λ             band centre (components span λ/2 … 2λ)
RESOLVABLE: dict[str, float | None] = {
    "smooth": None, "unknown": None, "ribbed": 1.0, "grooved": 1.0, "knurled": 1.0 / np.sqrt(2.0),
    "dotted": 1.0, "threaded": 1.0, "rough": 1.0,
}


def resolvable_by(texture: Texture, marker_pitch: float = 0.95, pixel: float = 0.203, cell: float | None = None) -> str:
    """Which channel can resolve ``texture`` by Nyquist (period >= 2 × sample spacing).

    ======== =================================== =====================================
    answer   condition (period from RESOLVABLE)   meaning
    ======== =================================== =====================================
    markers  period >= 2 · marker_pitch           the marker flow field sees the pattern
    image    2 · pixel <= period < 2 · pitch      only the tactile image sees it
    neither  period < 2 · pixel, smooth, A = 0    aliased or nothing to see
    ======== =================================== =====================================

    With the defaults (0.95 mm markers, 0.203 mm pixels): markers from 1.9 mm, image from 0.406 mm.
    ``cell``: the contact solve's grid spacing, when the image is rendered from a simulation; the
    image then resolves no finer than that grid (gelstereo2: 0.406 mm cells, image from 0.81 mm).
    """
    if cell is not None:
        pixel = max(pixel, cell)
    factor = RESOLVABLE.get(texture.kind)
    if factor is None or texture.amplitude <= 0.0:
        return "neither"
    period = texture.wavelength * factor
    if period >= 2.0 * marker_pitch:
        return "markers"
    if period >= 2.0 * pixel:
        return "image"
    return "neither"
