"""End-to-end dataset generation speed: objects, touches, height fields, sensor, labels and disk.

    python -m benchmarks.dataset [--quick] [--samples N] [--profile gelstereo2]

Generates into a temporary folder (removed afterwards) and reports samples/s, the projected time of a
100,000-sample dataset, and the share of time outside the JAX stages.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time

import jax

from benchmarks.common import report
from fgcltp_jax.data import generate as gen
from fgcltp_jax.objects.library import build_library


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--samples", type=int, default=None)
    parser.add_argument("--profile", default="gelstereo2")
    parser.add_argument("--touches-per-shard", type=int, default=None)
    args = parser.parse_args(argv)
    on_cpu = jax.default_backend() == "cpu"
    per_shard = args.touches_per_shard or (64 if on_cpu else 512)
    samples = args.samples or (per_shard * 6 * (2 if args.quick else 6))
    start = time.perf_counter()
    objects = build_library()
    library_s = time.perf_counter() - start
    config = gen.GeneratorConfig(profile=args.profile, num_samples=samples, touches_per_shard=per_shard)
    with tempfile.TemporaryDirectory() as root:
        # Warm-up shard (compilation) in its own folder, excluded from the timing.
        warm = dataclasses.replace(config, num_samples=config.samples_per_shard)
        gen.generate(warm, f"{root}/warm")
        shard_times = []
        start = time.perf_counter()
        last = [start]

        def progress(done, total):
            now = time.perf_counter()
            shard_times.append(now - last[0])
            last[0] = now

        dataset = gen.generate(config, f"{root}/data", progress=progress)
        seconds = time.perf_counter() - start
        dataset.verify()
    rate = len(dataset) / seconds
    rows = [[len(dataset), per_shard * 6, f"{seconds:.1f}", f"{rate:.1f}", f"{100_000 / rate / 60:.1f}", f"{library_s:.1f}"]]
    report(
        "dataset",
        ["samples", "samples/shard", "seconds", "samples/s", "min per 100k", "library build s"],
        rows,
        {"profile": args.profile, "samples": len(dataset), "samples_per_s": round(rate, 2), "minutes_per_100k": round(100_000 / rate / 60, 2), "library_build_s": round(library_s, 2)},
    )


if __name__ == "__main__":
    main()
