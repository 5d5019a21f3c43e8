"""Sensor profiles: the geometry, material, markers, optics and noise of one vision-based tactile sensor.

A profile is a frozen, hashable dataclass, so it can be a static argument of ``jax.jit``. Every number
below says where it comes from; "assumed" marks a plausible value we chose where no public figure exists.
"""

from __future__ import annotations

import dataclasses
import numpy as np


@dataclasses.dataclass(frozen=True)
class Lighting:
    """A top-down, GelSight-style rendering: coloured directional lights on a Lambertian gel."""

    directions: tuple[tuple[float, float, float], ...]  # unit-ish vectors towards each light, sensor frame
    colors: tuple[tuple[float, float, float], ...]  # RGB of each light
    ambient: tuple[float, float, float]  # RGB of a flat, unlit gel
    relief_gain: float  # exaggeration of surface slopes (the optics of a thin reflective coating)
    marker_color: tuple[float, float, float]
    marker_radius: float  # mm

    def __post_init__(self):
        if len(self.directions) != len(self.colors) or not self.directions:
            raise ValueError("Lighting needs one colour per light direction and at least one light")
        if self.marker_radius <= 0:
            raise ValueError(f"marker_radius must be > 0 mm, got {self.marker_radius}")


@dataclasses.dataclass(frozen=True)
class NoiseModel:
    """Measurement noise of a clean simulated reading (independent Gaussian; zero disables a term)."""

    marker_std: tuple[float, float, float] = (0.0, 0.0, 0.0)  # mm, x / y / z of each marker
    image_std: float = 0.0  # per pixel and channel, image in [0, 1]
    force_std: tuple[float, float, float] = (0.0, 0.0, 0.0)  # N
    torque_std: tuple[float, float, float] = (0.0, 0.0, 0.0)  # N mm


@dataclasses.dataclass(frozen=True)
class SensorProfile:
    """One tactile sensor. Lengths in mm, moduli in MPa (so forces come out in N).

    Frame: origin at the centre of the undeformed gel face, x and y in its plane, z along the outward
    normal (towards the object); the gel fills -thickness <= z <= 0. The contact grid has square cells
    of side ``cell_size`` covering the face: ``grid = (ny, nx)``, ``face = grid * cell_size``.
    """

    name: str
    grid: tuple[int, int]  # contact-solve cells (ny, nx)
    cell_size: float  # mm
    thickness: float  # elastomer thickness h, mm
    young: float  # MPa
    poisson: float
    friction: float  # Coulomb coefficient between gel and objects
    marker_grid: tuple[int, int]  # (rows, cols)
    marker_pitch: float  # mm
    image_size: tuple[int, int]  # (H, W) pixels of the rendered tactile image
    lighting: Lighting
    noise: NoiseModel = NoiseModel()
    max_depth_ratio: float = 0.85  # deepest allowed press, as a fraction of the thickness
    source: str = ""  # where the numbers come from

    def __post_init__(self):
        problems = []
        if len(self.grid) != 2 or min(self.grid) < 8:
            problems.append(f"grid must be (ny, nx) with at least 8 cells each, got {self.grid}")
        if not self.cell_size > 0:
            problems.append(f"cell_size must be > 0 mm, got {self.cell_size}")
        if not self.thickness > 0:
            problems.append(f"thickness must be > 0 mm, got {self.thickness}")
        if not self.young > 0:
            problems.append(f"young must be > 0 MPa, got {self.young}")
        if not 0.0 <= self.poisson < 0.5:
            problems.append(f"poisson must lie in [0, 0.5), got {self.poisson}")
        if not self.friction >= 0:
            problems.append(f"friction must be >= 0, got {self.friction}")
        if min(self.marker_grid) < 2 or not self.marker_pitch > 0:
            problems.append(f"need at least 2 x 2 markers at a pitch > 0, got {self.marker_grid} at {self.marker_pitch}")
        if min(self.image_size) < 8:
            problems.append(f"image_size must be at least 8 x 8, got {self.image_size}")
        if not 0 < self.max_depth_ratio < 1:
            problems.append(f"max_depth_ratio must lie in (0, 1), got {self.max_depth_ratio}")
        if not problems:
            span = (np.array(self.marker_grid[::-1]) - 1) * self.marker_pitch
            if np.any(span > np.array(self.face)):
                problems.append(f"marker span {tuple(span)} mm exceeds the face {self.face} mm")
        if problems:
            raise ValueError(f"invalid sensor profile {self.name!r}: " + "; ".join(problems))

    @property
    def face(self) -> tuple[float, float]:
        """(width along x, height along y) of the gel face, mm."""
        return self.grid[1] * self.cell_size, self.grid[0] * self.cell_size

    @property
    def num_markers(self) -> int:
        return self.marker_grid[0] * self.marker_grid[1]

    @property
    def max_depth(self) -> float:
        return self.max_depth_ratio * self.thickness

    @property
    def shear_modulus(self) -> float:
        return self.young / (2.0 * (1.0 + self.poisson))

    @property
    def effective_modulus(self) -> float:
        """Plane-strain modulus E* = E / (1 - nu^2) (a rigid indenter on the gel)."""
        return self.young / (1.0 - self.poisson**2)

    def cell_centers(self) -> tuple[np.ndarray, np.ndarray]:
        """1-D x and y coordinates (mm) of the contact-grid cell centres."""
        ny, nx = self.grid
        x = (np.arange(nx) + 0.5) * self.cell_size - 0.5 * self.face[0]
        y = (np.arange(ny) + 0.5) * self.cell_size - 0.5 * self.face[1]
        return x, y

    def marker_rest(self) -> np.ndarray:
        """(rows * cols, 3) rest positions of the markers on the undeformed face, row-major from -y, -x."""
        rows, cols = self.marker_grid
        x = (np.arange(cols) - 0.5 * (cols - 1)) * self.marker_pitch
        y = (np.arange(rows) - 0.5 * (rows - 1)) * self.marker_pitch
        xx, yy = np.meshgrid(x, y)
        return np.stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)], axis=-1)

    def replace(self, **changes) -> "SensorProfile":
        return dataclasses.replace(self, **changes)


_WARM_RGB = Lighting(
    directions=((0.866, 0.0, 0.5), (-0.433, 0.75, 0.5), (-0.433, -0.75, 0.5)),
    colors=((0.55, 0.12, 0.10), (0.10, 0.50, 0.14), (0.10, 0.16, 0.60)),
    ambient=(0.32, 0.33, 0.36),
    relief_gain=4.0,
    marker_color=(0.05, 0.05, 0.06),
    marker_radius=0.22,
)

GELSTEREO2 = SensorProfile(
    name="gelstereo2",
    grid=(64, 64),
    cell_size=26.0 / 64,
    thickness=3.8,
    young=0.25,
    poisson=0.47,
    friction=1.0,
    marker_grid=(23, 23),
    marker_pitch=0.95,
    image_size=(128, 128),
    lighting=Lighting(
        directions=((0.0, 0.94, 0.34), (0.81, -0.47, 0.34), (-0.81, -0.47, 0.34)),
        colors=((0.50, 0.30, 0.22), (0.22, 0.46, 0.30), (0.24, 0.30, 0.55)),
        ambient=(0.28, 0.28, 0.30),
        relief_gain=8.0,
        marker_color=(0.04, 0.04, 0.05),
        marker_radius=0.2,
    ),
    # Stereo reconstruction of markers is noisier than Tac3D's single-camera tracking (assumed 3x).
    noise=NoiseModel(marker_std=(0.003, 0.003, 0.012), image_std=0.01, force_std=(0.005, 0.005, 0.02)),
    source=(
        "Face, gel thickness, modulus, Poisson ratio and the 23 x 23 marker grid at 0.95 mm follow this "
        "project's reading of GelStereo 2.0 (Cui et al.) and the FG-CLTP paper's N = 529; friction of "
        "silicone on rigid parts assumed 1.0; lighting and noise assumed."
    ),
)

DMTAC = SensorProfile(
    name="dmtac",
    grid=(48, 48),
    cell_size=20.0 / 48,
    thickness=2.5,
    young=0.5032,
    poisson=0.49,
    friction=0.8,
    marker_grid=(20, 20),
    marker_pitch=1.0,
    image_size=(96, 96),
    lighting=_WARM_RGB,
    noise=NoiseModel(
        marker_std=(0.00097, 0.00097, 0.00436), image_std=0.008, force_std=(0.003, 0.0025, 0.0255)
    ),
    source=(
        "A DM-Tac-M-like sensor: 20 x 20 markers over a ~20 mm face as in a real Tac3D HDL1 frame; "
        "E = 0.5032 MPa, nu = 0.49 and the marker / resultant-force noise from the Tac3D HDL1 datasheet; "
        "gel thickness 2.5 mm and friction 0.8 assumed."
    ),
)

GELSIGHT_MINI = SensorProfile(
    name="gelsight_mini",
    grid=(36, 48),
    cell_size=0.39,
    thickness=3.0,
    young=0.3,
    poisson=0.48,
    friction=1.2,
    marker_grid=(7, 9),
    marker_pitch=1.9,
    image_size=(120, 160),
    lighting=dataclasses.replace(_WARM_RGB, relief_gain=6.0, marker_radius=0.35),
    noise=NoiseModel(marker_std=(0.01, 0.01, 0.03), image_std=0.012, force_std=(0.01, 0.01, 0.03)),
    source=(
        "A GelSight-Mini-like sensor: the 18.6 x 14.3 mm sensing area of GelSight Mini's datasheet "
        "(here 18.7 x 14.0 on a 0.39 mm grid) with its sparse 7 x 9 marker gel; gel thickness, modulus, "
        "friction, lighting and noise assumed (GelSight Mini reports no markers' 3D positions, so the "
        "marker cloud is what a photometric-stereo pipeline would give)."
    ),
)

PROFILES: dict[str, SensorProfile] = {p.name: p for p in (GELSTEREO2, DMTAC, GELSIGHT_MINI)}


def get_profile(name: str) -> SensorProfile:
    try:
        return PROFILES[name]
    except KeyError:
        raise KeyError(f"unknown sensor profile {name!r}; known: {sorted(PROFILES)}") from None

