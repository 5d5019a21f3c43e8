"""The named pretraining configurations, defined once for every script that trains or evaluates.

``cpu-small``: tiny towers, a few minutes on a 2-core CPU, on the small dataset that
:func:`ensure_data` generates when its folder is missing. ``gpu-full``: the 100k dataset, base towers,
bf16 (paper scale).
"""

from __future__ import annotations

from pathlib import Path

from fgcltp_jax.data.generate import GENERATOR_PRESETS, GeneratorConfig, ensure_generated
from fgcltp_jax.models.fgcltp import ModelConfig
from fgcltp_jax.train.loop import PretrainConfig
from fgcltp_jax.train.optim import OptimizerConfig, ScheduleConfig

PRETRAIN_PRESETS = {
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
        # cuDNN's fused attention where it runs (a GPU): the faster step, measured (docs/results.md).
        model=ModelConfig(point_preset="base", image_preset="base", embed_dim=512, bf16=True, attention="auto"),
        optimizer=OptimizerConfig(schedule=ScheduleConfig(peak_lr=5e-4, warmup_steps=500)),
        batch_size=256,
        epochs=10,
        # One thread cannot build batches as fast as a base step consumes them: captions and
        # tokenising are Python-bound (the clouds and images are then finished on the GPU).
        loader_workers=-1,
        log_every=50,
        checkpoint_every=1000,
    ),
}


def ensure_data(config: PretrainConfig, generator: GeneratorConfig = GENERATOR_PRESETS["cpu-small"]) -> None:
    """The dataset ``generator`` describes (by default the small one a CPU preset needs) in
    ``config.data``: generated where the folder holds none, regenerated where it holds that config's
    dataset from an older generator version (``data.generate.ensure_generated``)."""
    if not (Path(config.data) / "manifest.json").exists():
        print(f"no dataset at {config.data}: generating {generator.num_samples} samples")
    ensure_generated(generator, config.data)
