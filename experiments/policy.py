"""3D-TLA against DP and ACT in the MJX tactile tasks: the paper's Table IV, with intervals and ablations.

    python -m experiments.policy [cpu-small | gpu-full | main] [--tasks ...] [--methods tla dp act dp_t act_t]
        [--ablations no_touch cltp notoken random stage1_only no_stage1] [--seeds 0 1 2] [--episodes N] [--shard K/N] [--report-only]
        [--shift] [--obs.clock]

Stages, each written to OUT and reused when run again (``fgcltp_jax.policy.study``): demonstrations
-> pre-flight probe -> frozen encoders (the paper study's runs, trained there when missing) -> touch
features -> training (the seeds of an arm as one vmapped program, resumable) -> evaluation on the
same held-out seeds for every arm (and the expert, and the grasp-blind expert) -> the report
(``OUT/report/table_iv.md``, ``results.json``: pooled success with Wilson intervals, the spread over
training seeds, McNemar against 3D-TLA, a 20-trial column). ``--shard K/N`` runs every N-th job from
the K-th, for several GPUs or calls; ``--report-only`` writes the report from ``OUT/eval`` alone.
``--shift`` evaluates every row again in scenes randomised beyond the demonstrations' ranges (a wider
hole range, board height and tilt); ``--obs.clock`` gives every method the episode clock ``t / horizon``
(off by default; such a study needs its own ``--out``).
"""

from __future__ import annotations

from fgcltp_jax.cli import parse_with_presets
from fgcltp_jax.policy.study import POLICY_PRESETS, PolicyStudyConfig, run


def main(argv: list[str] | None = None) -> None:
    run(parse_with_presets(PolicyStudyConfig, POLICY_PRESETS, "cpu-small", argv, __doc__))


if __name__ == "__main__":
    main()
