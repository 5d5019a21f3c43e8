"""Evaluation of one variant's seeds, as the paper study runs it: the features of every seed from one pass
over each split, then each evaluator on each seed's row.

    python -m benchmarks.evaluation [--quick] [--preset gpu-full] [--variant fgcltp] [--seeds 5] [--out DIR] [--evals ...]
        [--random-text] [--passes N]

The datasets are the preset's three (``OUT/data``, generated first when missing and not timed; ``--quick``:
the ``cpu-small`` towers on 512 source and 256 target frames). The towers are each seed's untrained init
(``train.loop.build``, the text tower from MiniLM as a run starts): an evaluation's cost does not depend on
the weights, and restoring them is left out. Figures, from the study's own evaluation and its timing: seconds for
the inputs (every seed's features from one pass over each split), for each evaluator (run once over all seeds'
rows, ``Evaluator.run_many``), and for the whole evaluation. ``--passes N`` evaluates N
times in one process, each pass as a study's next variant (new parameter arrays of the same values): the
clouds replayed from the first pass (``features.EvalBatches``) and its compiled programs reused, so pass 2
on is a study's steady cost a variant. Target (``gpu-full``, 5 seeds, one H100): the whole evaluation in
<= 60 s.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp

from benchmarks.common import report
from fgcltp_jax.eval import study
from fgcltp_jax.eval.features import EvalBatches
from fgcltp_jax.eval.stages import SeedFeatures
from fgcltp_jax.train.loop import build, loader_for, seed_configs
from fgcltp_jax.train.seeds import stack

TARGET_S = 60.0


def paper_config(preset: str, quick: bool, seeds: int, out: Path, evals: tuple[str, ...] | None,
                 random_text: bool = False) -> study.PaperConfig:
    config = study.PAPER_PRESETS[preset]
    changes = {"out": out, "seeds": seeds, "evals": evals or config.evals}
    if random_text:
        changes["pretrain"] = dataclasses.replace(config.pretrain, pretrained_text=False)
    if quick:
        changes.update(source_samples=512, target_samples=256)
    return dataclasses.replace(config, **changes)


def untrained(run, seeds: int):
    """``(model, params stacked over seeds)``: every seed's init as its run's first step sees it."""
    loader = loader_for(dataclasses.replace(seed_configs(run)[0], batch_size=2, loader_workers=0), "test")
    try:
        sample = next(iter(loader.epoch(0)))
    finally:
        loader.close()
    model, state = build(run, sample)
    params = state.params if seeds > 1 else stack([state.params])
    # On the accelerator once, as a restored run's are (``build`` leaves them on the host).
    return model, jax.block_until_ready(jax.device_put(params, jax.devices()[0]))


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="cpu-small towers, small datasets (a CPU check of the harness)")
    parser.add_argument("--preset", default=None, choices=sorted(study.PAPER_PRESETS), help="default: gpu-full, or cpu-small with --quick")
    parser.add_argument("--variant", default="fgcltp")
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--out", type=Path, default=None, help="where the datasets are (or go); default: a temporary folder")
    parser.add_argument("--evals", nargs="+", default=None, help="default: the preset's")
    parser.add_argument("--passes", type=int, default=1,
                        help="evaluate this many times in one process, each pass as a study's next variant "
                             "(the first pass's clouds and compiled programs reused)")
    parser.add_argument("--random-text", action="store_true",
                        help="the text tower at its random init (MiniLM's weights not needed; the tokenizer is): the cost is the same")
    args = parser.parse_args(argv)
    if args.seeds < 1:
        parser.error(f"--seeds must be positive, got {args.seeds}")
    preset = args.preset or ("cpu-small" if args.quick else "gpu-full")
    if args.passes < 1:
        parser.error(f"--passes must be positive, got {args.passes}")
    with tempfile.TemporaryDirectory() as tmp:
        config = paper_config(preset, args.quick, args.seeds, args.out or Path(tmp), tuple(args.evals) if args.evals else None,
                              args.random_text)
        data = study.datasets(config)
        run = study.run_config(config, args.variant, data["gelstereo2"])
        trained = untrained(run, args.seeds)
        batches = EvalBatches()  # the study's: a split's clouds built by the first encoder, replayed for the next
        passes = []
        for k in range(args.passes):
            # Each pass's files go to a folder of their own, never into a study's eval/ (nor a pass's into the next's).
            config_k = dataclasses.replace(config, out=Path(tmp) / f"evaluation{k}")
            run_k = study.run_config(config_k, args.variant, data["gelstereo2"])
            model, params = trained
            # New arrays of the same values: a later pass is another encoder to every per-parameters cache, as the next variant is.
            towers = (model, params if k == 0 else jax.tree.map(jnp.copy, params))
            group = SeedFeatures(run_k, data, config.eval_batch, batches=batches, trained=towers)
            results: dict = {"variants": {}}
            began = time.perf_counter()
            study.evaluate(config_k, args.variant, dict(zip(study.rows(config_k, args.variant), group.caches())), results)
            passes.append((time.perf_counter() - began, [result["timing"] for result in results["variants"].values()]))
    # Each part as the study times it, summed over the rows: the inputs (the first row's: every seed's features),
    # then each evaluator (run once over every row; each row holds its share).
    rows, figures = [], {}
    for k, (whole, timings) in enumerate(passes):
        prefix, label = ("", "") if k == 0 else (f"pass{k + 1}_", f"pass {k + 1}: ")
        for part in timings[0]:
            seconds = sum(t[part] for t in timings)
            rows.append([label + part, len(timings), f"{seconds:.1f}"])
            figures[f"{prefix}{part}_s"] = round(seconds, 2)
        rows.append([label + "whole evaluation", args.seeds, f"{whole:.1f}"])
        figures[f"{prefix}whole_s"] = round(whole, 2)
    samples = {"source_samples": config.source_samples, "target_samples": config.target_samples}
    figures = {"preset": preset, "variant": args.variant, "seeds": args.seeds, "random_text": args.random_text, "passes": args.passes,
               **samples, **figures, "target_whole_s": TARGET_S}
    report("evaluation", ["part", "seeds", "seconds"], rows, figures)
    return figures


if __name__ == "__main__":
    main()
