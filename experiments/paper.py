"""The paper's evaluation, end to end: data, the four pretrained variants, every evaluation, tables.

    python -m experiments.paper [cpu-small | gpu-full] [--out DIR] [--evals probes transfer] ...

Stages, each written to OUT and reused when run again (delete a stage's output to redo it; a variant
whose evaluation JSON files are in ``OUT/eval`` is not trained again, so a run can move machines with
the data stage and that folder alone):
1. data: a gelstereo2 dataset (the source), its real-proxy twin (the same touches, perturbed
   observations) and a dmtac dataset (another sensor, never seen in training);
2. pretraining of fgcltp, fgcltp_notoken, cltp and image2d on the source;
3. per variant: linear probes (Fig. 5), MLP regression (Table II), zero-shot classification (the
   evaluators of ``--evals``, by name from ``fgcltp_jax.eval``'s registry; all of them by default);
4. cross-sensor transfer of the fgcltp encoder (Table III), right after fgcltp's evaluation and with
   its source features: probes fitted on the source and applied unchanged to the real-proxy and
   dmtac test sets, probes fitted on each target for reference;
5. the report: markdown and CSV tables, PNG plots, ``results.json`` with every number; it ends by
   printing the tables and describing one touch. ``--report-only`` writes it from ``OUT/eval`` alone
   (no data, no training), for results brought back from another machine.

The config, its presets and the stages are library code (``fgcltp_jax.eval.study``); this is their
command line.

The variants are independent stages, so on one large GPU they can share it once the data stage is
done: two processes with disjoint ``--variants`` (``XLA_PYTHON_CLIENT_MEM_FRACTION=0.45`` each and
half the loader workers each, ``--pretrain.loader-workers 7`` on 16 cores), then one run with every
variant, which reuses all their stages and writes the whole report. One process trains while the
other compiles, starts its loader or fits probes, so two variants finish sooner side by side than
one after the other (docs/results.md). Run the data stage alone first: two processes generating one
dataset would write the same shards.
"""

from __future__ import annotations

from fgcltp_jax.cli import parse_with_presets
from fgcltp_jax.eval.study import PAPER_PRESETS, PaperConfig, run


def main(argv: list[str] | None = None) -> None:
    run(parse_with_presets(PaperConfig, PAPER_PRESETS, "cpu-small", argv, __doc__))


if __name__ == "__main__":
    main()
