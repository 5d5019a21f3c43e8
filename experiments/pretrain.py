"""FG-CLTP pretraining (and its baselines) on a Contact3D-Sim dataset.

    python -m experiments.pretrain [PRESET] [--data DIR] [--workdir DIR] [--model.variant cltp] ...

PRESET (``fgcltp_jax.train.presets``): ``cpu-small`` (tiny towers, a few minutes on a 2-core CPU; generates its small dataset when
the folder is missing) or ``gpu-full`` (the 100k dataset, base towers, bf16: paper scale). Every field
of ``PretrainConfig`` is a flag; ``--seeds N`` trains seeds SEED..SEED+N-1 as one vmapped program, each
a run of its own in ``WORKDIR/seed<s>``. Rerunning the same command resumes from the last checkpoint; Ctrl-C
or SIGTERM saves one first. ``JAX_COMPILATION_CACHE_DIR=outputs/jax_cache`` (JAX's own setting) keeps the compiled
step for the next run. A corrupt checkpoint, a corrupt or other-version dataset, a non-finite loss and a
work folder of other seeds stop the run with one line naming the problem (exit status 1); ``--resume-from-last-good`` resumes
past a corrupt checkpoint from the newest good one.
"""

from __future__ import annotations

from fgcltp_jax.cli import parse_with_presets
from fgcltp_jax.data.store import DatasetError
from fgcltp_jax.train.checkpoints import CorruptCheckpointError
from fgcltp_jax.train.guards import NonFiniteLossError
from fgcltp_jax.train.loop import PretrainConfig, train
from fgcltp_jax.train.seeds import SeedLayoutError
from fgcltp_jax.train.presets import PRETRAIN_PRESETS, ensure_data


def main(argv: list[str] | None = None) -> None:
    config = parse_with_presets(PretrainConfig, PRETRAIN_PRESETS, "cpu-small", argv, __doc__)
    ensure_data(config)
    try:
        result = train(config)
    except (CorruptCheckpointError, DatasetError, NonFiniteLossError, SeedLayoutError) as err:
        raise SystemExit(f"error: {err}") from None
    result.pop("params", None)
    rounded = lambda v: round(v, 4) if isinstance(v, float) else v  # noqa: E731
    print({k: [rounded(x) for x in v] if isinstance(v, list) else rounded(v) for k, v in result.items()})


if __name__ == "__main__":
    main()
