"""The project's main job on an embedded default.

    python -m experiments.main [PRESET] [--out-dir DIR] [--seed N] ...

It simulates a handful of touches (press, slide, twist; three sensor profiles and the real-proxy
perturbation), prints their forces and solver statistics, writes a gallery PNG, describes one touch in
the three caption styles, and then runs the paper's evaluation end to end on its small CPU preset
(``experiments.paper cpu-small``: data, the four pretrained variants, probes, regression, zero-shot,
cross-sensor transfer), printing the tables and describing one touch; last, a short policy stage
(``experiments.policy main``): a tiny 3D-TLA trained on a few insert_tube demonstrations with that
run's FG-CLTP encoder, evaluated on 16 held-out seeds against the grasp-blind expert,
with a trajectory plot. Minutes on a 2-core CPU (timed in docs/results.md); a second run reuses the
finished stages.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import jax
import numpy as np

from fgcltp_jax import sensor
from fgcltp_jax.cli import parse_with_presets
from fgcltp_jax.eval.gallery import GalleryItem, write_gallery
from fgcltp_jax.data import labels, language
from fgcltp_jax.objects import vocab
from fgcltp_jax.objects import analytic
from fgcltp_jax.sensor import real_proxy


@dataclasses.dataclass(frozen=True)
class MainConfig:
    out_dir: Path = Path("outputs/main")
    """Folder for everything this run writes."""
    seed: int = 0
    """Seed of the real-proxy perturbation."""
    profiles: tuple[str, ...] = ("gelstereo2", "dmtac", "gelsight_mini")
    """Sensor profiles to show (the first gets every primitive)."""
    paper: bool = True
    """Run the paper's evaluation (``experiments.paper``'s ``fgcltp_jax.eval.study``) after the gallery."""
    policy: bool = True
    """Then train and evaluate a tiny 3D-TLA (``experiments.policy main``) with the paper run's encoder."""


PRESETS = {"cpu-small": MainConfig()}


def _touches(profile):
    """(title, height field, motion) of one press, slide and twist each."""
    depth = min(1.2, 0.8 * profile.max_depth)
    return [
        ("sphere R 8 mm, press", analytic.sphere(profile, 8.0), sensor.Motion.make(depth=depth)),
        ("cylinder R 4 mm at 30 deg, slide 1 mm along +x", analytic.cylinder(profile, 4.0, np.deg2rad(30)), sensor.Motion.make(depth=depth, slide=(1.0, 0.0))),
        ("box edge at 60 deg, press", analytic.box_edge(profile, np.deg2rad(60), offset=-1.0), sensor.Motion.make(depth=0.6 * depth)),
        ("flat punch R 3 mm, twist +6 deg", analytic.flat_punch(profile, 3.0), sensor.Motion.make(depth=0.5 * depth, twist=np.deg2rad(6))),
    ]


def run(config: MainConfig) -> Path:
    profiles = [sensor.get_profile(name) for name in config.profiles]
    items = []
    print(f"{'touch':58s} {'Fz [N]':>8s} {'|Ft| [N]':>8s} {'area mm2':>8s} {'iters n/t':>9s} {'ms':>7s}")
    for index, profile in enumerate(profiles):
        touches = _touches(profile) if index == 0 else _touches(profile)[:1]
        for title, height, motion in touches:
            start = time.perf_counter()
            reading = jax.block_until_ready(sensor.simulate(profile, height, motion))
            ms = (time.perf_counter() - start) * 1e3
            w = np.asarray(reading.wrench)
            area = float(np.asarray(reading.contact_mask).sum()) * profile.cell_size**2
            label = f"{profile.name}: {title}"
            print(f"{label:58s} {w[2]:8.3f} {np.hypot(w[0], w[1]):8.3f} {area:8.2f} {int(reading.normal_iterations):4d}/{int(reading.tangential_iterations):<4d} {ms:7.1f}")
            items.append(GalleryItem.from_reading(label, profile, reading))
    first = profiles[0]
    title, height, motion = _touches(first)[0]
    clean = sensor.simulate(first, height, motion)
    proxy = real_proxy.perturb(first, clean, jax.random.key(config.seed))
    lost = int((~np.asarray(proxy.marker_valid)).sum())
    items.append(
        GalleryItem(
            f"{first.name}: {title} (real-proxy)", first, np.asarray(proxy.image), np.asarray(clean.depth_map),
            np.asarray(clean.pressure), np.asarray(proxy.marker_rest), np.asarray(proxy.marker_displacement),
            np.asarray(proxy.wrench), notes=f"{lost} markers lost",
        )
    )
    path = write_gallery(items, config.out_dir / "gallery.png")
    print(f"wrote {path}")
    describe_touch(first, *_touches(first)[1])
    if config.paper:
        from fgcltp_jax.eval import study

        print("\nThe paper's evaluation, cpu-small preset:")
        study.run(dataclasses.replace(study.PAPER_PRESETS["cpu-small"], out=config.out_dir / "paper"))
    if config.policy:
        from fgcltp_jax.policy import study as policy_study

        print("\nA tiny 3D-TLA on insert_tube (experiments.policy main):")
        preset = policy_study.POLICY_PRESETS["main"]
        policy_study.run(dataclasses.replace(preset, out=config.out_dir / "policy", paper_out=config.out_dir / "paper"))
    return path


def describe_touch(profile, title, height, motion, category="cylinder", texture="smooth") -> None:
    reading = sensor.simulate(profile, height, motion)
    lab = labels.compute(profile, reading.marker_displacement, reading.contact_mask, reading.wrench)
    sample = {name: np.asarray(value) for name, value in vars(lab).items()}
    sample.update(
        object_class=vocab.class_index(vocab.SHAPE_CLASSES, category),
        texture=vocab.class_index(vocab.TEXTURE_CLASSES, texture),
        texture_valid=True,
    )
    print(f"\n{profile.name}: {title}")
    for style in language.STYLES:
        print(f"  {style:8s} {language.describe_sample(sample, style, profile.image_size)}")


def main(argv: list[str] | None = None) -> None:
    run(parse_with_presets(MainConfig, PRESETS, "cpu-small", argv, __doc__))

if __name__ == "__main__":
    main()
