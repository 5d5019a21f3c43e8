"""A finished (or interrupted) pretraining run, read back from its work folder.

``restore(workdir)`` gives ``(model, params, config)`` from the latest checkpoint alone: the config is
the JSON record saved with every checkpoint and the parameters are read without the optimizer state,
so evaluation needs neither the dataset the run trained on nor the training loop.
"""

from __future__ import annotations

from pathlib import Path

from fgcltp_jax import cli
from fgcltp_jax.models.fgcltp import FGCLTP
from fgcltp_jax.train.checkpoints import Checkpointer
from fgcltp_jax.train.loop import PretrainConfig
from fgcltp_jax.train.seeds import recorded_seeds


def _latest(workdir: str | Path) -> tuple[Checkpointer, int]:
    checkpointer = Checkpointer(Path(workdir) / "checkpoints", create=False)
    step = checkpointer.latest_step()
    if step is None:
        checkpointer.close()
        seeds = recorded_seeds(workdir)
        if seeds is not None:
            raise FileNotFoundError(f"{workdir} holds the runs of seeds {list(seeds)}, each in its own folder: pass {Path(workdir) / f'seed{seeds[0]}'} (or another seed's)")
        raise FileNotFoundError(f"no checkpoint in {Path(workdir) / 'checkpoints'}: train the run first")
    return checkpointer, step


def latest_record(workdir: str | Path) -> tuple[int, dict]:
    """``(step, record)`` of the latest checkpoint of the run in ``workdir``, its arrays left unread."""
    checkpointer, step = _latest(workdir)
    try:
        return step, checkpointer.restore_record(step)
    finally:
        checkpointer.close()


def config_of(workdir: str | Path) -> PretrainConfig:
    """The training config of the run in ``workdir``, as its latest checkpoint recorded it."""
    return cli.from_dict(PretrainConfig, latest_record(workdir)[1]["config"])


def restore(workdir: str | Path) -> tuple[FGCLTP, dict, PretrainConfig]:
    """``(model, params, config)`` of the run in ``workdir`` at its latest checkpoint."""
    checkpointer, step = _latest(workdir)
    try:
        state, record = checkpointer.restore(step)
    finally:
        checkpointer.close()
    config = cli.from_dict(PretrainConfig, record["config"])
    return FGCLTP(config.model), state["params"], config
