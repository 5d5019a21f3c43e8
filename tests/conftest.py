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


def _shared_folder(tmp_path_factory):
    """The run's folder that every xdist worker sees (their temporary folders are siblings in it)."""
    base = tmp_path_factory.getbasetemp()
    return base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base


@pytest.fixture(scope="session")
def pretrain_data(tmp_path_factory):
    """The pretraining tests' dataset: 96 frames in 2 shards (read only: copy it to damage it). Made once
    for the whole run: the first worker generates it under a lock and the other finds it finished. It is
    verified under the lock too, so its hash stamp is written once, before any test reads or copies it."""
    from filelock import FileLock

    from fgcltp_jax.data import generate as gen
    from fgcltp_jax.data.store import open_dataset
    from fgcltp_jax.data.touches import TouchConfig

    shared = _shared_folder(tmp_path_factory)
    root = shared / "pretrain_data_shared" / "data"
    with FileLock(str(shared / "pretrain_data_shared.lock")):
        gen.generate(gen.GeneratorConfig(num_samples=96, touches_per_shard=8, touch=TouchConfig(points=16_384)), root)
        open_dataset(root).verify(cached=True)
    return root


@pytest.fixture(scope="session", autouse=True)
def _session_compilation_cache(tmp_path_factory):
    """One cache folder for the whole run, shared by the xdist workers (their temporary folders are
    siblings), so a program one worker compiled is read back by the other. Switched on here, before any
    module's fixture runs: a fixture that trains a model as the first thing a worker does compiles
    into it too, so later tests read those programs back."""
    path = _shared_folder(tmp_path_factory) / "jax_cache_shared"
    path.mkdir(exist_ok=True)
    use_session_cache(path)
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
    """Switch JAX's persistent cache to the session's folder ``path`` (a module-scoped fixture that runs
    a study, which switches it to the study's own folder, calls it itself)."""
    import jax
    from jax.experimental.compilation_cache import compilation_cache as jax_cache

    from fgcltp_jax.train import compilation_cache

    if jax.config.jax_compilation_cache_dir != str(path):
        compilation_cache.enable(path)
        jax.config.update("jax_compilation_cache_max_size", 1 << 34)  # a size bound turns on the file lock: two workers share it
        jax_cache.reset_cache()
