"""The paper's evaluation, end to end: data, the pretrained variants, every evaluation, tables.

    python -m experiments.paper [cpu-small | gpu-full | gpu-seeds] [--out DIR] [--evals probes transfer] ...

Stages, each written to OUT and reused when run again (delete a stage's output to redo it; a variant
whose evaluation JSON files are in ``OUT/eval`` is not trained again, so a run can move machines with
the data stage and that folder alone):
1. data: a gelstereo2 dataset (the source), its real-proxy twin (the same touches, perturbed
   observations) and a dmtac dataset (another sensor, never seen in training); split by touch as the
   paper's, or with ``--split-by-object`` whole objects held out for the test splits (run it into its
   own ``--out``);
2. pretraining of the variants on the source (``--variants``; ``cpu-small``: fgcltp, fgcltp_notoken,
   cltp and image2d; ``gpu-full``: those, the other cells of the captions x regression factorial and
   the touch-image and random-init controls, ``models.fgcltp.VARIANTS``; ``gpu-seeds``: the 3-seed pilot of
   fgcltp, fgcltp_notoken and cltp at gpu-full's data and towers, 3 epochs), the point towers on xyz
   alone as the paper's (``--displacement-channels``: the 6-channel extension, rows ``<variant> disp``);
   ``--seeds N`` trains each variant's N seeds as one program, on the data of ``--data-seed``;
3. per variant (per seed): linear probes (Fig. 5), MLP regression (Table II), zero-shot classification
   and cross-sensor transfer (Table III: probes fitted on the source and applied unchanged to the
   real-proxy and dmtac test sets, probes fitted on each target for reference): the evaluators of
   ``--evals``, by name from ``fgcltp_jax.eval``'s registry, all of them by default;
4. the report: markdown and CSV tables, PNG plots, ``results.json`` with every number (with several
   seeds, each table's mean +- sd over seeds and its difference from fgcltp paired by seed, with a
   95 % t-interval: ``eval.seed_summary``); it ends by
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
