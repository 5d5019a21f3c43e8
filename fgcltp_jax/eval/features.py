"""Frozen-encoder features of a dataset split, computed once, batched and jitted.

A run's model and parameters come from ``train.restore(workdir)``; ``eval_loader`` reads a split the
way the run saw it (its caption style and point channels), and ``extract`` runs the frozen tactile
tower over a loader and returns the features with every label key of its batches
(``loader.BATCH_LABELS``). Another sensor's tactile images, at its own resolution, are resampled
(bilinear) to the size the run's image tower was trained on: the image-only variant can then be read
across sensors as the point towers are.

An eval loader is unshuffled and unaugmented, so its clouds are the same for every variant that reads
points of the same channels: ``EvalBatches`` keeps each split's batches (the clouds and the labels)
from the first pass in memory and replays them for the next encoder, so a study builds each split's
clouds once rather than once a variant. Images are not kept: one variant reads them (image2d), and at
``gpu-full`` they would take 40 GB.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Iterator

import jax
import jax.numpy as jnp
import numpy as np

from fgcltp_jax.data.augment import AugmentConfig
from fgcltp_jax.data.loader import BATCH_LABELS, LoaderConfig, TactileLoader
from fgcltp_jax.models.fgcltp import FGCLTP
from fgcltp_jax.shapes import pad_rows, padded_size
from fgcltp_jax.train.runs import PretrainConfig


def eval_loader(config: PretrainConfig, data: str, split: str, batch_size: int = 64, tokenizer=None, **changes) -> TactileLoader:
    """A deterministic, unshuffled, unaugmented loader of ``split`` with the run's caption style, no
    captions (features need none; ``captions=True`` in ``changes`` brings them back, with a
    ``tokenizer``) and only the encoder's own input (``input_name``: the clouds, or the images of a model
    without a point tower; ``inputs`` in ``changes`` for others). Batches with captions are built in the
    run's ``loader_workers`` processes (the same batches, sooner); without them a batch's host half is a
    few milliseconds, less than starting the processes costs, so it is built in this process (``workers``
    in ``changes`` overrides either)."""
    captions = bool(changes.get("captions", False))
    loader_config = LoaderConfig(
        batch_size=batch_size, split=split, seed=config.seed, shuffle=False, drop_last=False,
        caption_style=config.model.caption_style, paraphrases=False, captions=False,
        displacement_channels=config.model.displacement_channels, augment=AugmentConfig(),
        workers=config.loader_workers if captions else 0, inputs=(input_name(config.model),),
    )
    return TactileLoader(data, dataclasses.replace(loader_config, **changes), tokenizer=tokenizer)


def input_name(model_config) -> str:
    """The batch field ``FGCLTP.encode`` reads for a model config: its points, or the image of a
    model without a point tower."""
    return "points" if "tactile" in model_config.modalities else "image"


class _Replay:
    """A loader's ``epoch``/``close`` over batches already built."""

    def __init__(self, batches: list[dict]):
        self.batches = batches

    def epoch(self, epoch: int = 0) -> Iterator[dict]:
        return iter(self.batches)

    def close(self) -> None:
        return None


class _Recording:
    """A loader whose one pass is kept (the fields ``keep``) and handed to ``done`` once it is complete."""

    def __init__(self, loader: TactileLoader, keep: tuple[str, ...], done):
        self.loader, self.keep, self.done = loader, keep, done

    def epoch(self, epoch: int = 0) -> Iterator[dict]:
        kept = []
        for batch in self.loader.epoch(epoch):
            kept.append({k: batch[k] for k in self.keep if k in batch})
            yield batch
        self.done(kept)  # only a whole pass is kept

    def close(self) -> None:
        self.loader.close()


class EvalBatches:
    """The batches of the eval loaders of one process, by (dataset, split, batch size, point channels):
    the first pass over a split is kept and every later point encoder replays it (module notes); an
    image encoder reads the loader itself. Memory: one copy of each split's clouds and labels (for 100k
    frames of 529 x 3 points, 0.6 GB). ``keep=False``: every pass reads the loader (nothing is kept)."""

    def __init__(self, keep: bool = True):
        self._kept: dict[tuple, list[dict]] = {}
        self._keep = keep

    def loader(self, config: PretrainConfig, data: str, split: str, batch_size: int = 64):
        """``eval_loader(config, data, split, batch_size)``'s batches (the encoder's input and the labels): a
        replay where this split was read before, else the loader itself, its pass kept."""
        name = input_name(config.model)
        if name != "points" or not self._keep:
            return eval_loader(config, data, split, batch_size)
        key = (str(data), split, int(batch_size), bool(config.model.displacement_channels), name)
        if key in self._kept:
            return _Replay(self._kept[key])
        keep = (name, *BATCH_LABELS)
        return _Recording(eval_loader(config, data, split, batch_size), keep, lambda kept: self._kept.setdefault(key, kept))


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
    """Features (N, D) of the frozen tactile tower over one pass of ``loader`` (a ``TactileLoader`` or
    ``EvalBatches.loader``), plus label fields.

    ``seeds``: ``params`` are several seeds' stacked on a leading axis (``train.seeds``); one pass over
    the data encodes every batch with all of them, and the features are (seeds, N, D)."""
    encode = _encode_seeds_fn(model) if seeds else _encode_fn(model)
    field = input_name(model.config)
    chunks: dict[str, list] = {"features": []}
    try:
        for batch in loader.epoch(0):
            b = len(batch["index"])
            size = padded_size(b)  # the short last batch runs the full batches' program
            inputs = {field: jnp.asarray(pad_rows(batch[field], size))}
            chunks["features"].append(encode(params, inputs)[..., :b, :])  # fetched at the end: the device runs ahead
            for name in BATCH_LABELS:
                if name in batch:
                    chunks.setdefault(name, []).append(np.asarray(batch[name]))
    finally:
        loader.close()
    features = np.concatenate([np.asarray(f) for f in chunks.pop("features")], axis=1 if seeds else 0)
    return {"features": features, **{k: np.concatenate(v) for k, v in chunks.items()}}
