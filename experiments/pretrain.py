"""FG-CLTP pretraining (and its baselines) on a Contact3D-Sim dataset.

    python -m experiments.pretrain [PRESET] [--data DIR] [--workdir DIR] [--model.variant cltp] ...

PRESET: ``cpu-small`` (tiny towers, a few minutes on a 2-core CPU; generates its small dataset when
the folder is missing) or ``gpu-full`` (the 100k dataset, base towers, bf16: paper scale). Every field
of ``PretrainConfig`` is a flag. Rerunning the same command resumes from the last checkpoint; Ctrl-C
saves one first. ``JAX_COMPILATION_CACHE_DIR=outputs/jax_cache`` (JAX's own setting) keeps the compiled
step for the next run. A corrupt checkpoint, a corrupt or other-version dataset and a non-finite loss
stop the run with one line naming the problem (exit status 1); ``--resume-from-last-good`` resumes
past a corrupt checkpoint from the newest good one.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from fgcltp_jax.cli import parse_with_presets
from fgcltp_jax.data.store import DatasetError
from fgcltp_jax.train.checkpoints import CorruptCheckpointError
from fgcltp_jax.train.guards import NonFiniteLossError
from fgcltp_jax.train.loop import PretrainConfig, train
from fgcltp_jax.train.model import ModelConfig
from fgcltp_jax.train.optim import OptimizerConfig, ScheduleConfig

PRESETS = {
    "cpu-small": PretrainConfig(
        data="outputs/contact3d-small",
        workdir="outputs/pretrain/cpu-small/fgcltp",
        model=ModelConfig(point_preset="tiny", image_preset="tiny", embed_dim=128),
        optimizer=OptimizerConfig(schedule=ScheduleConfig(peak_lr=1e-3, warmup_steps=10)),
        batch_size=32,
        epochs=2,
        log_every=5,
        checkpoint_every=50,
    ),
    "gpu-full": PretrainConfig(
        data="outputs/contact3d",
        workdir="outputs/pretrain/gpu-full/fgcltp",
        model=ModelConfig(point_preset="base", image_preset="base", embed_dim=512, bf16=True),
        optimizer=OptimizerConfig(schedule=ScheduleConfig(peak_lr=5e-4, warmup_steps=500)),
        batch_size=256,
        epochs=10,
        # One thread built 740-763 samples/s of batches on the H100 machine, a seventh of the step's
        # speed on synthetic batches: captions and tokenising are Python-bound (the clouds and
        # images are then finished on the GPU).
        loader_workers=-1,
        log_every=50,
        checkpoint_every=1000,
    ),
}


def ensure_data(config: PretrainConfig, num_samples: int = 1536) -> None:
    """Generate the small dataset a CPU preset needs, if its folder is missing."""
    if (Path(config.data) / "manifest.json").exists():
        return
    from fgcltp_jax.data.generate import GeneratorConfig, generate

    print(f"no dataset at {config.data}: generating {num_samples} samples")
    generate(GeneratorConfig(num_samples=num_samples, touches_per_shard=32), config.data)


def main(argv: list[str] | None = None) -> None:
    config = parse_with_presets(PretrainConfig, PRESETS, "cpu-small", argv, __doc__)
    ensure_data(config)
    try:
        result = train(config)
    except (CorruptCheckpointError, DatasetError, NonFiniteLossError) as err:
        raise SystemExit(f"error: {err}") from None
    result.pop("params", None)
    print({k: round(v, 4) if isinstance(v, float) else v for k, v in result.items()})


if __name__ == "__main__":
    main()
