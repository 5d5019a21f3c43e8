import os

import pytest

# Tests run on the CPU and must not grab a GPU's memory if one is present.
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import dataclasses  # noqa: E402

from fgcltp_jax.models.fgcltp import ModelConfig  # noqa: E402
from fgcltp_jax.models.text_minilm import MiniLMConfig  # noqa: E402
from fgcltp_jax.train.loop import PretrainConfig  # noqa: E402
from fgcltp_jax.train.optim import OptimizerConfig, ScheduleConfig  # noqa: E402

# Shared helpers (``from tests.conftest import tiny_config``), so that no test module imports another.
TINY_TEXT = MiniLMConfig(hidden_size=32, num_layers=1, num_heads=2, intermediate_size=64, max_position=64)
"""A one-layer MiniLM-shaped text tower, trained from random init (no pretrained weights needed)."""


def tiny_config(data, workdir, **changes) -> PretrainConfig:
    """A pretraining config that trains in seconds on a CPU: tiny towers, batch 16, no pretrained text."""
    config = PretrainConfig(
        data=str(data),
        workdir=str(workdir),
        model=ModelConfig(point_preset="tiny", image_preset="tiny", embed_dim=32, text=TINY_TEXT),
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


@pytest.fixture(scope="session")
def _session_compilation_cache(tmp_path_factory):
    """One cache folder for the whole run, shared by the xdist workers (their temporary folders are
    siblings), so a program one worker compiled is read back by the other."""
    base = tmp_path_factory.getbasetemp()
    path = (base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "jax_cache_shared"
    path.mkdir(exist_ok=True)
    return path


@pytest.fixture(autouse=True)
def _compilation_cache(_session_compilation_cache):
    """Every test compiles through one persistent compilation cache for the session, so a program an
    earlier test compiled (the same tiny train step, say) is read back rather than compiled again. A
    study run in a test switches JAX's cache to its own folder for the whole process
    (``train.compilation_cache``); it is switched back after the test, so that later tests neither
    write into a temporary folder of an earlier one nor depend on the order tests run in."""
    use_session_cache(_session_compilation_cache)
    yield
    use_session_cache(_session_compilation_cache)


def use_session_cache(path) -> None:
    """Switch JAX's persistent cache to the session's folder ``path`` (a module-scoped fixture, set up
    before the autouse one, calls it itself)."""
    import jax
    from jax.experimental.compilation_cache import compilation_cache as jax_cache

    from fgcltp_jax.train import compilation_cache

    if jax.config.jax_compilation_cache_dir != str(path):
        compilation_cache.enable(path)
        jax.config.update("jax_compilation_cache_max_size", 1 << 34)  # a size bound turns on the file lock: two workers share it
        jax_cache.reset_cache()
