"""Frozen-encoder features of a dataset split, computed once, batched and jitted.

A run's model and parameters come from ``train.restore(workdir)``; ``eval_loader`` reads a split the
way the run saw it (its caption style and point channels), and ``extract`` runs the frozen tactile
tower over a loader and returns the features with every label key of its batches
(``loader.BATCH_LABELS``). Another sensor's tactile images, at its own resolution, are resampled
(bilinear) to the size the run's image tower was trained on: the image-only variant can then be read
across sensors as the point towers are.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from fgcltp_jax.data.augment import AugmentConfig
from fgcltp_jax.data.loader import BATCH_LABELS, LoaderConfig, TactileLoader
from fgcltp_jax.models.fgcltp import FGCLTP
from fgcltp_jax.shapes import pad_rows, padded_size
from fgcltp_jax.train.runs import PretrainConfig


def eval_loader(config: PretrainConfig, data: str, split: str, batch_size: int = 64, tokenizer=None, **changes) -> TactileLoader:
    """A deterministic, unshuffled, unaugmented loader of ``split`` with the run's caption style and
    no captions (features need none; ``captions=True`` in ``changes`` brings them back, with a
    ``tokenizer``). It builds batches in the run's ``loader_workers`` processes (the same batches,
    sooner)."""
    loader_config = LoaderConfig(
        batch_size=batch_size, split=split, seed=config.seed, shuffle=False, drop_last=False,
        caption_style=config.model.caption_style, paraphrases=False, captions=False,
        displacement_channels=config.model.displacement_channels, augment=AugmentConfig(),
        workers=config.loader_workers,
    )
    return TactileLoader(data, dataclasses.replace(loader_config, **changes), tokenizer=tokenizer)


def fit_images(batch: dict, size: tuple[int, int]) -> dict:
    """``batch`` with its ``image`` (B, H, W, 3) resampled to ``size`` where it differs."""
    image = batch.get("image")
    if image is None or tuple(image.shape[1:3]) == tuple(size):
        return batch
    return {**batch, "image": jax.image.resize(image, (image.shape[0], *size, image.shape[-1]), "bilinear")}


def _encode(model: FGCLTP, params, batch):
    return model.apply({"params": params}, fit_images(batch, model.config.image_size), method=FGCLTP.encode)


@functools.lru_cache(maxsize=8)
def _encode_fn(model: FGCLTP):
    return jax.jit(functools.partial(_encode, model))


@functools.lru_cache(maxsize=8)
def _encode_seeds_fn(model: FGCLTP):
    return jax.jit(jax.vmap(functools.partial(_encode, model), in_axes=(0, None)))


def extract(model: FGCLTP, params, loader: TactileLoader, *, seeds: bool = False) -> dict[str, np.ndarray]:
    """Features (N, D) of the frozen tactile tower over one pass of ``loader``, plus label fields.

    ``seeds``: ``params`` are several seeds' stacked on a leading axis (``train.seeds``); one pass over
    the data encodes every batch with all of them, and the features are (seeds, N, D)."""
    encode = _encode_seeds_fn(model) if seeds else _encode_fn(model)
    chunks: dict[str, list] = {"features": []}
    try:
        for batch in loader.epoch(0):
            b = len(batch["index"])
            size = padded_size(b)  # the short last batch runs the full batches' program
            inputs = {k: jnp.asarray(pad_rows(batch[k], size)) for k in ("points", "image") if k in batch}
            chunks["features"].append(encode(params, inputs)[..., :b, :])  # fetched at the end: the device runs ahead
            for name in BATCH_LABELS:
                if name in batch:
                    chunks.setdefault(name, []).append(np.asarray(batch[name]))
    finally:
        loader.close()
    features = np.concatenate([np.asarray(f) for f in chunks.pop("features")], axis=1 if seeds else 0)
    return {"features": features, **{k: np.concatenate(v) for k, v in chunks.items()}}
