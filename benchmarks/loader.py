"""Training-batch throughput of the pretraining loader (read, augment, unify, caption, tokenise).

    python -m benchmarks.loader [--quick] [--data DIR] [--batch 256] [--workers 0 2 ...] [--tokenizer FILE]

Without ``--data`` a small dataset is generated into a temporary folder first (not timed). Each row
builds ``--batches`` training batches (paraphrases and the default augmentation on, as in
pretraining) after one untimed batch that starts the workers and compiles the unify step.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

from benchmarks.common import report
from fgcltp_jax.data import generate as gen
from fgcltp_jax.data.augment import AugmentConfig
from fgcltp_jax.data.loader import LoaderConfig, TactileLoader
from fgcltp_jax.text.tokenizer import TextTokenizer


def samples_per_second(root, batch: int, workers: int, batches: int, tokenizer) -> float:
    config = LoaderConfig(batch_size=batch, augment=AugmentConfig(marker_dropout=0.05, rotation_deg=15.0), workers=workers, prefetch=2)
    loader = TactileLoader(root, config, tokenizer=tokenizer)
    try:
        it = iter(loader.epoch(0))
        next(it)
        start, n = time.perf_counter(), 0
        for _ in range(batches):
            next(it)
            n += batch
        seconds = time.perf_counter() - start
        it.close()
        return n / seconds
    finally:
        loader.close()


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--data", default=None)
    parser.add_argument("--batch", type=int, default=None)
    parser.add_argument("--batches", type=int, default=None)
    parser.add_argument("--workers", type=int, nargs="+", default=None)
    parser.add_argument("--tokenizer", default=None, help="a tokenizer.json (default: the installed MiniLM's)")
    args = parser.parse_args(argv)
    batch = args.batch or (64 if args.quick else 256)
    batches = args.batches or (3 if args.quick else 10)
    workers = args.workers or [0, max((os.cpu_count() or 3) - 2, 1)]
    tokenizer = TextTokenizer.from_pretrained(args.tokenizer)
    with tempfile.TemporaryDirectory() as tmp:
        root = args.data
        if root is None:
            need = batch * (batches + 2)
            root = os.path.join(tmp, "ds")
            gen.generate(gen.GeneratorConfig(num_samples=int(need / 0.85) + 1, touches_per_shard=32), root)
        rows, figures = [], {"batch": batch}
        for w in workers:
            rate = samples_per_second(root, batch, w, batches, tokenizer)
            rows.append([w, f"{rate:,.0f}"])
            figures[f"samples_per_s_workers{w}"] = round(rate, 1)
    report(f"benchmarks.loader: training batches of {batch}", ["worker processes", "samples/s"], rows, figures)


if __name__ == "__main__":
    main()
