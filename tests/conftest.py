import os

import pytest

# Tests run on the CPU and must not grab a GPU's memory if one is present.
os.environ.setdefault("JAX_PLATFORMS", "cpu")


# Helpers shared by several test modules. Imports stay inside them, so that a session that needs none
# (the store's tests, say) does not import JAX for them.


def tiny_text_config():
    """A one-layer random MiniLM: the text tower of the pretraining tests."""
    from fgcltp_jax.models.text_minilm import MiniLMConfig

    return MiniLMConfig(hidden_size=32, num_layers=1, num_heads=2, intermediate_size=64, max_position=64)


def tiny_config(data, workdir, **changes):
    """The pretraining tests' run: tiny towers, batches of 16, a log every step, a checkpoint every 4."""
    import dataclasses

    from fgcltp_jax.train.loop import PretrainConfig
    from fgcltp_jax.train.model import ModelConfig
    from fgcltp_jax.train.optim import OptimizerConfig, ScheduleConfig

    config = PretrainConfig(
        data=str(data),
        workdir=str(workdir),
        model=ModelConfig(point_preset="tiny", image_preset="tiny", embed_dim=32, text=tiny_text_config()),
        optimizer=OptimizerConfig(schedule=ScheduleConfig(peak_lr=1e-3, warmup_steps=6)),
        batch_size=16,
        epochs=20,
        pretrained_text=False,
        paraphrases=False,
        log_every=1,
        checkpoint_every=4,
        progress=False,
    )
    return dataclasses.replace(config, **changes)


@pytest.fixture(scope="session")
def pretrain_data(tmp_path_factory):
    """The pretraining tests' dataset: 96 frames in 2 shards (read only: copy it to damage it)."""
    from fgcltp_jax.data import generate as gen
    from fgcltp_jax.data.touches import TouchConfig

    root = tmp_path_factory.mktemp("pretrain") / "data"
    gen.generate(gen.GeneratorConfig(num_samples=96, touches_per_shard=8, touch=TouchConfig(points=16_384)), root)
    return root
