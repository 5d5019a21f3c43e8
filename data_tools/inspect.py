"""Look at a dataset: a PNG gallery of samples and a histogram of every label.

    python -m data_tools.inspect DIR [--out DIR/inspect] [--samples 8] [--seed 0]

The gallery shows, per sample, the tactile image, the depth map with the contact outline, the marker
displacement field and the labels as text; ``labels.png`` has one histogram per label (valid values
only, with the share of valid samples in each title).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import tyro  # noqa: E402

from fgcltp_jax.data import store  # noqa: E402
from fgcltp_jax.data.loader import markers_on_lattice, unit_rest_frames  # noqa: E402
from fgcltp_jax.data.touches import PRIMITIVES  # noqa: E402
from fgcltp_jax.eval.gallery import GalleryItem, write_gallery  # noqa: E402
from fgcltp_jax.io_utils import atomic_path  # noqa: E402
from fgcltp_jax.sensor.profiles import SensorProfile, get_profile  # noqa: E402

_HISTOGRAMS = [
    ("depth", None, "mm"), ("area", None, "fraction of face"), ("position_region", "position_valid", "region (0-8)"),
    ("axis_deg", "axis_valid", "deg"), ("slide_deg", "slide_valid", "deg"), ("slide_mm", None, "mm"),
    ("twist_rad", "twist_valid", "rad"), ("shape", "shape_valid", "class"), ("object_class", None, "class"),
    ("texture", "texture_valid", "class"),
    ("primitive", None, "primitive"), ("wrench_fz", None, "N"), ("split", None, "0 train / 1 test"),
]


@dataclasses.dataclass(frozen=True)
class InspectArgs:
    root: tyro.conf.Positional[Path]
    """Dataset folder."""
    out: Path | None = None
    """Where the PNGs go (default: ROOT/inspect)."""
    samples: int = 8
    seed: int = 0


def label_text(sample: dict, meta: dict) -> str:
    def val(name, valid=None, fmt="{:.1f}"):
        if valid is not None and not bool(sample[valid]):
            return "invalid"
        return fmt.format(float(sample[name]))

    shape = meta["vocab"]["shape"][int(sample["shape"])] if bool(sample["shape_valid"]) else "no contact"
    category = meta["vocab"]["object_class"][int(sample["object_class"])]
    texture = meta["vocab"]["texture"][int(sample["texture"])]
    sign = {1: "ccw", -1: "cw"}.get(int(sample["twist_sign"]), "invalid")
    return (
        f"{meta['objects'][int(sample['object'])]['name']} ({category}, {texture}; patch {shape}), {PRIMITIVES[int(sample['primitive'])]} "
        f"frame {int(sample['frame'])}\ndepth {float(sample['depth']):.2f} mm, area {float(sample['area']):.3f}, "
        f"region {int(sample['position_region'])}\naxis {val('axis_deg', 'axis_valid')} deg, "
        f"slide {val('slide_deg', 'slide_valid')} deg, twist {sign}"
    )


def profile_of(meta: dict) -> SensorProfile:
    return get_profile(meta["profile"]["name"])


def run(args: InspectArgs) -> tuple[Path, Path]:
    dataset = store.open_dataset(args.root)
    meta = dataset.metadata
    profile = profile_of(meta)
    out = args.out or Path(args.root) / "inspect"
    rest = np.asarray(meta["marker_rest"], np.float32)
    rests = unit_rest_frames(meta, rest, args.root)  # each sensor unit's own no-contact frame
    rng = np.random.default_rng(args.seed)
    picks = np.sort(rng.choice(len(dataset), min(args.samples, len(dataset)), replace=False))
    items = []
    for i in picks:
        s = dataset[int(i)]
        unit = int(s["sensor_unit"]) if "sensor_unit" in s else 0
        displacement = markers_on_lattice(s["markers"][None], [unit], rests, rest)[0] - rest
        items.append(
            GalleryItem(
                title=f"sample {i}", profile=profile, image=s["image"].astype(np.float32) / 255.0,
                depth_map=s["depth_map"].astype(np.float32), pressure=None, contact_mask=s["contact_mask"],
                marker_rest=rests[unit], marker_displacement=displacement, wrench=s["wrench"], notes=label_text(s, meta),
            )
        )
    gallery = write_gallery(items, out / "gallery.png")

    fig, axes = plt.subplots(3, 4, figsize=(16, 10))
    for ax, (name, valid, unit) in zip(axes.ravel(), _HISTOGRAMS):
        values = dataset.field("wrench")[:, 2] if name == "wrench_fz" else dataset.field(name)
        mask = np.ones(len(values), bool) if valid is None else dataset.field(valid).astype(bool)
        ax.hist(np.asarray(values, np.float64)[mask], bins=40, color="tab:blue")
        ax.set_title(f"{name} ({mask.mean() * 100:.0f} % valid)", fontsize=10)
        ax.set_xlabel(unit, fontsize=8)
    fig.suptitle(f"{args.root}: {len(dataset)} samples, profile {profile.name}")
    fig.tight_layout()
    labels_png = out / "labels.png"
    with atomic_path(labels_png) as tmp:
        fig.savefig(tmp, dpi=80, format="png")
    plt.close(fig)
    print(f"wrote {gallery} and {labels_png}")
    return gallery, labels_png


def main(argv=None) -> None:
    run(tyro.cli(InspectArgs, args=argv, description=__doc__))


if __name__ == "__main__":
    main()
