"""Frozen-encoder features of a dataset split, computed once, batched and jitted.

``trained(config)`` rebuilds a pretraining run's model and restores its latest parameters;
``extract`` runs the frozen tactile tower (and, for zero-shot, the text tower) over a loader and
returns the features with every label field the loader passes through.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from fgcltp_jax.data.loader import AugmentConfig, LoaderConfig, TactileLoader
from fgcltp_jax.train import loop
from fgcltp_jax.train.checkpoints import Checkpointer
from fgcltp_jax.train.model import FGCLTP

LABEL_FIELDS = (
    "depth", "area", "position_px", "position_valid", "position_region", "axis_deg", "axis_valid", "slide_deg",
    "slide_valid", "twist_sign", "twist_valid", "shape", "texture", "texture_valid", "object", "index",
    "targets", "target_valid",
)


def trained(config: loop.PretrainConfig, data: str | None = None):
    """(model, params) of the run in ``config.workdir`` (its latest checkpoint)."""
    # One small in-process batch gives the shapes (no worker processes, whatever the run used).
    loader = loop.loader_for(dataclasses.replace(config, data=data or config.data, loader_workers=0, batch_size=2))
    first = next(iter(loader.epoch(0)))
    model, _, state = loop.build(dataclasses.replace(config, pretrained_text=False), first)
    checkpointer = Checkpointer(f"{config.workdir}/checkpoints", create=False)
    step = checkpointer.latest_step()
    if step is None:
        raise FileNotFoundError(f"no checkpoint in {config.workdir}/checkpoints: train the run first")
    state, _ = checkpointer.restore(step, state)
    checkpointer.close()
    return model, state.params


def eval_loader(config: loop.PretrainConfig, data: str, split: str, batch_size: int = 64, **changes) -> TactileLoader:
    """A deterministic, unshuffled, unaugmented loader of ``split`` with the run's caption style and
    no captions (features need none; ``captions=True`` in ``changes`` brings them back). It builds
    batches in the run's ``loader_workers`` processes (the same batches, sooner)."""
    loader_config = LoaderConfig(
        batch_size=batch_size, split=split, seed=config.seed, shuffle=False, drop_last=False,
        caption_style=config.model.caption_style, paraphrases=False, captions=False,
        displacement_channels=config.model.displacement_channels, augment=AugmentConfig(),
        workers=config.loader_workers,
    )
    return TactileLoader(data, dataclasses.replace(loader_config, **changes))


@functools.lru_cache(maxsize=8)
def _encode_fn(model: FGCLTP):
    return jax.jit(lambda params, batch: model.apply({"params": params}, batch, method=FGCLTP.encode))


def extract(model: FGCLTP, params, loader: TactileLoader) -> dict[str, np.ndarray]:
    """Features (N, D) of the frozen tactile tower over one pass of ``loader``, plus label fields."""
    encode = _encode_fn(model)
    chunks: dict[str, list] = {"features": []}
    try:
        for batch in loader.epoch(0):
            inputs = {k: jnp.asarray(batch[k]) for k in ("points", "image") if k in batch}
            chunks["features"].append(encode(params, inputs))  # fetched at the end: the device runs ahead
            for name in LABEL_FIELDS:
                if name in batch:
                    chunks.setdefault(name, []).append(np.asarray(batch[name]))
    finally:
        loader.close()
    chunks["features"] = [np.asarray(f) for f in chunks["features"]]
    return {k: np.concatenate(v) for k, v in chunks.items()}
