"""A PNG gallery of touches: tactile image, depth map, marker displacement field and pressure."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from fgcltp_jax.io_utils import atomic_path  # noqa: E402
from fgcltp_jax.sensor.profiles import SensorProfile  # noqa: E402


@dataclasses.dataclass
class GalleryItem:
    title: str
    profile: SensorProfile
    image: np.ndarray  # (H, W, 3)
    depth_map: np.ndarray  # (ny, nx) mm
    pressure: np.ndarray | None  # (ny, nx) MPa; None shows the contact mask instead
    marker_rest: np.ndarray  # (N, 3) mm
    marker_displacement: np.ndarray  # (N, 3) mm, NaN rows are lost markers
    wrench: np.ndarray  # (6,)
    notes: str = ""
    contact_mask: np.ndarray | None = None  # (ny, nx) bool; derived from the pressure when absent

    @classmethod
    def from_reading(cls, title, profile, reading, notes: str = "") -> "GalleryItem":
        r = {k: np.asarray(getattr(reading, k)) for k in ("image", "depth_map", "pressure", "markers", "marker_displacement", "wrench")}
        return cls(title, profile, r["image"], r["depth_map"], r["pressure"], r["markers"] - r["marker_displacement"], r["marker_displacement"], r["wrench"], notes)

    def mask(self) -> np.ndarray:
        return self.contact_mask if self.contact_mask is not None else self.pressure > 0


def write_gallery(items: list[GalleryItem], path: str | Path, *, dpi: int = 90) -> Path:
    """One row per touch; written atomically to ``path`` (PNG)."""
    if not items:
        raise ValueError("write_gallery needs at least one touch")
    fig, axes = plt.subplots(len(items), 4, figsize=(14, 3.4 * len(items)), squeeze=False)
    for row, item in zip(axes, items):
        fx, fy = item.profile.face
        extent = (-fx / 2, fx / 2, -fy / 2, fy / 2)
        row[0].imshow(item.image, extent=extent)
        row[0].set_title(f"{item.title}\ntactile image ({item.profile.name})", fontsize=9)
        im = row[1].imshow(item.depth_map, origin="lower", extent=extent, cmap="viridis")
        if item.mask().any():
            row[1].contour(item.mask(), levels=[0.5], origin="lower", extent=extent, colors="w", linewidths=0.8)
        row[1].set_title(f"depth map, max {item.depth_map.max():.2f} mm", fontsize=9)
        fig.colorbar(im, ax=row[1], fraction=0.046, label="mm")
        d, rest = item.marker_displacement, item.marker_rest
        ok = np.isfinite(d).all(axis=1)
        q = row[2].quiver(rest[ok, 0], rest[ok, 1], d[ok, 0], d[ok, 1], -d[ok, 2], cmap="magma", angles="xy", scale_units="xy", scale=0.25, width=0.004)
        row[2].set_xlim(extent[:2]), row[2].set_ylim(extent[2:]), row[2].set_aspect("equal")
        row[2].set_title("marker displacement (x4), colour = indentation", fontsize=9)
        fig.colorbar(q, ax=row[2], fraction=0.046, label="mm")
        if item.pressure is not None:
            im = row[3].imshow(item.pressure * 1e3, origin="lower", extent=extent, cmap="inferno")
            fig.colorbar(im, ax=row[3], fraction=0.046, label="kPa")
            name = "pressure"
        else:
            row[3].imshow(item.mask(), origin="lower", extent=extent, cmap="gray")
            name = "contact"
        w = item.wrench
        row[3].set_title(f"{name}; F = ({w[0]:.2f}, {w[1]:.2f}, {w[2]:.2f}) N\nM = ({w[3]:.1f}, {w[4]:.1f}, {w[5]:.1f}) N mm", fontsize=9)
        if item.notes:
            row[3].text(0.02, 0.02, item.notes, transform=row[3].transAxes, fontsize=7, color="w", va="bottom",
                        bbox=dict(facecolor="black", alpha=0.5, linewidth=0))
        for ax in row:
            ax.tick_params(labelsize=7)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")
    plt.close(fig)
    return Path(path)
