"""Touches per second of the sensor model (one frame: contact solves, markers, image, wrench).

    python -m benchmarks.sensor [--quick] [--profile gelstereo2] [--batches 1 64 1024]

Each batch mixes indenters (spheres, cylinders, box edges, flat punches), depths, slides and twists,
so the solvers' iteration counts are those of real data. Compilation is excluded.
"""

from __future__ import annotations

import argparse

import jax
import numpy as np

from benchmarks.common import report, time_call
from fgcltp_jax import sensor
from fgcltp_jax.objects import analytic


def random_touches(profile, batch: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    makers = [
        lambda: analytic.sphere(profile, rng.uniform(3, 20), rng.uniform(-4, 4, 2)),
        lambda: analytic.cylinder(profile, rng.uniform(2, 10), rng.uniform(0, np.pi), rng.uniform(-3, 3, 2)),
        lambda: analytic.box_edge(profile, rng.uniform(0, 2 * np.pi), rng.uniform(-3, 3)),
        lambda: analytic.flat_punch(profile, rng.uniform(2, 6), rng.uniform(-3, 3, 2)),
    ]
    heights = np.stack([makers[i % 4]() for i in range(batch)])
    angle = rng.uniform(0, 2 * np.pi, batch)
    dist = rng.uniform(0, 1.5, batch) * (rng.uniform(size=batch) < 0.5)
    motion = sensor.Motion.make(
        depth=rng.uniform(0.1, 0.8, batch) * profile.max_depth,
        slide=np.stack([dist * np.cos(angle), dist * np.sin(angle)], -1),
        twist=rng.uniform(-0.1, 0.1, batch) * (rng.uniform(size=batch) < 0.5),
    )
    sensor.check_inputs(profile, heights, motion)
    return heights, motion


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small batches and few repeats")
    parser.add_argument("--profile", default="gelstereo2")
    parser.add_argument("--batches", type=int, nargs="*", default=None)
    args = parser.parse_args(argv)
    profile = sensor.get_profile(args.profile)
    batches = args.batches or ([1, 64] if args.quick else [1, 64, 1024])
    fn = jax.jit(lambda h, m: sensor.model.sense_batch(profile, h, m))
    rows, figures = [], {"profile": profile.name, "grid": list(profile.grid), "image": list(profile.image_size)}
    for batch in batches:
        heights, motion = random_touches(profile, batch)
        heights = jax.device_put(sensor.heightfield.clean(heights))
        motion = jax.device_put(motion)
        seconds = time_call(fn, heights, motion, repeats=2 if args.quick else 5, min_seconds=0.5 if args.quick else 2.0)
        out = fn(heights, motion)
        rate = batch / seconds
        rows.append([batch, f"{seconds * 1e3:.1f}", f"{rate:.1f}", int(np.max(out.normal_iterations)), int(np.max(out.tangential_iterations))])
        figures[f"touches_per_s_b{batch}"] = round(rate, 2)
    report("sensor", ["batch", "ms/call", "touches/s", "max normal it", "max tangential it"], rows, figures)


if __name__ == "__main__":
    main()
