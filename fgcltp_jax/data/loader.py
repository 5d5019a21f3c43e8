"""Streams a generated dataset (``data.store``) as fixed-shape numpy batches for pretraining.

One batch of ``TactileLoader.epoch(e)`` (B = batch size, L = ``max_text_length``,
K = ``len(targets.REGRESSION_TARGETS)``, N = markers of the profile):

=================== ============== ======== =======================================================
key                 shape          dtype    meaning
=================== ============== ======== =======================================================
``points``          (B, 529, C)    float32  unified cloud (``augment.clouds``), C = 3, or 6 with
                                            ``displacement_channels`` (xyz, then displacement / 10 mm)
``image``           (B, H, W, 3)   float32  tactile image in [0, 1]; ``points`` and ``image`` only where
                                            ``inputs`` names them (both by default)
``input_ids``       (B, L)         int32    tokenised caption ([CLS] ... [SEP] [PAD]...)
``attention_mask``  (B, L)         int32    1 on real tokens
``caption_id``      (B,)           int64    blake2b-8 hash of the caption text (duplicate-text mask); these three only with ``captions``
``targets``         (B, K)         float32  ``targets.targets_from_labels`` (after augmentation)
``target_valid``    (B, K)         bool     its validity mask
``depth``, ``area`` (B,)           float32  labels (mm, fraction of the face)
``position_px``     (B, 2)         float32  contact centroid (u, v) px, after augmentation (NaN if invalid)
``position_valid``  (B,)           bool
``position_region`` (B,)           int8     3 x 3 region 0-8 of ``position_px`` (-1 without contact)
``axis_deg``        (B,)           float32  principal axis in [0, 180), after augmentation (NaN if invalid)
``axis_valid``      (B,)           bool
``slide_deg``       (B,)           float32  slide direction in [0, 360), after augmentation (NaN if invalid)
``slide_valid``     (B,)           bool
``twist_sign``      (B,)           int8     +1 / -1 (0 if invalid)
``twist_valid``     (B,)           bool
``shape``           (B,)           int8     deformation shape, index into ``labels.SHAPE_CLASSES`` (-1 without contact)
``shape_valid``     (B,)           bool
``object_class``    (B,)           int16    the object's class, index into ``vocab.SHAPE_CLASSES``
``texture``         (B,)           int16    index into ``vocab.TEXTURE_CLASSES``
``texture_valid``   (B,)           bool
``object``          (B,)           int16    object id
``touch``           (B,)           int32    touch id (the frames of one press, slide or twist)
``index``           (B,)           int64    global sample index in the dataset
``rotation_deg``    (B,)           float32  in-plane rotation applied to this sample (0 without)
=================== ============== ======== =======================================================

The label keys (``depth`` ... ``index``) are ``BATCH_LABELS``: the stored ``labels.LABEL_FIELDS``
and ``object`` passed through, then the global index and the targets.

Sampling. The ``split`` field selects the samples (``"train"`` = 0, ``"test"`` = 1, ``"all"``). With
``shuffle`` an epoch is the permutation ``default_rng([seed, epoch])`` of the selected indices, so the
same (seed, epoch) gives identical batches and epochs differ; each batch is read shard by shard from
the memory-mapped store (never the whole dataset). Per-sample randomness (paraphrase choice, rotation,
marker dropout) comes from ``default_rng([seed, epoch, index])``, independent of the batch size.
``batch(indices, epoch)`` builds the batch of any global indices as that epoch would. ``epoch(e,
seeds=(s0, s1, ...))`` gives the batches of several seeds at once, each array with a leading seed
axis: row k is exactly seed ``sk``'s batch (the seeds of a vmapped run share one worker pool).

Captions. ``language.describe_sample`` of the (augmented) labels in ``caption_style``. With
``paraphrases`` each sample has a fixed pool of ``num_paraphrases`` phrasings (seeded by the loader
seed and the sample index) and every epoch picks one of them at random; without, the base description.
They are tokenised by the ``tokenizer`` the loader is given (the one of the text tower they train,
e.g. ``text.tokenizer.TextTokenizer.from_pretrained()``); a loader with ``captions=False`` needs none.

Displacement. A frame's displacement is measured against the rest frame of the sensor unit that took
it (the stored ``sensor_unit``, an index into the metadata's ``sensor_units``, each with its own
``marker_rest``), as a real sensor measures against its own no-contact frame: the one rule is
``markers_on_lattice``, which puts ``markers - unit rest`` on the dataset's lattice (its nominal
``marker_rest``, whose box fixes the unified frame; a unit's scaled rest normalises to the same frame).
A clean dataset's one unit is the ideal sensor, whose rest is the lattice: its markers are used as
stored. A real-proxy dataset without the units' rest frames is refused.

Augmentation (``AugmentConfig``, training-time only; the rules are ``data.augment``'s): marker dropout
and an in-plane rotation of cloud, image and labels together.

A batch is built in two halves: the host half (reads, randomness, label rotation, captions, tokens:
numpy and Python), in this process or in ``workers`` processes (``prefetch.WorkerPool``), and the
array half (``augment.clouds`` and ``augment.images``: JAX on the default device, in this process).
A ``prefetch.PrefetchIterator`` thread keeps ``prefetch`` batches ready.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import math
import os
import threading
from collections.abc import Iterator

import numpy as np

from fgcltp_jax.data import augment, labels, language, targets as target_rules
from fgcltp_jax.data.augment import AugmentConfig
from fgcltp_jax.data.prefetch import PrefetchIterator, WorkerPool, resolve_workers
from fgcltp_jax.data.store import Dataset, open_dataset

SPLITS: dict[str, int | None] = {"train": 0, "test": 1, "all": None}

STORED_LABELS: tuple[str, ...] = labels.LABEL_FIELDS + ("object", "touch")
"""The stored fields a batch passes through: the labels, the object id and the touch id (the frames of
one touch share it: readouts drawn on a share of the labels draw whole touches)."""
BATCH_LABELS: tuple[str, ...] = STORED_LABELS + ("index", "targets", "target_valid")
"""Every label key of a batch: the stored ones, the global sample index and the regression targets."""
_READ_FIELDS = ("markers", "image") + STORED_LABELS
INPUTS = ("points", "image")
"""The model inputs a loader can build: ``points`` from the stored markers, ``image`` from the stored image."""


@dataclasses.dataclass(frozen=True)
class LoaderConfig:
    batch_size: int = 64
    split: str = "train"
    """"train" | "test" | "all" (the dataset's ``split`` field: 0 train, 1 test)."""
    seed: int = 0
    shuffle: bool = True
    drop_last: bool | None = None
    """None: True for the train split, False otherwise."""
    caption_style: str = "tokens"
    """One of ``language.STYLES``."""
    paraphrases: bool = True
    """A random paraphrase per sample per epoch (seeded by (seed, epoch, index)); False: the base description."""
    num_paraphrases: int = 10
    """Size of each sample's paraphrase pool (the paper made ten per description)."""
    captions: bool = True
    """False: no captions, tokens or caption ids in the batches (feature extraction needs none, and
    they are most of a batch's host work)."""
    max_text_length: int = 64
    displacement_channels: bool = False
    """Points get 6 channels: unified xyz and displacement / 10 mm."""
    augment: AugmentConfig = AugmentConfig()
    prefetch: int = 2
    """Batches prepared ahead by a background thread (0: prepared in the consumer's thread)."""
    workers: int = 0
    """Processes that build the host half of each batch (reads, captions, tokens: Python-bound, one
    thread cannot feed a GPU): 0 builds them in-process, -1 uses all cores but two. The array half
    (clouds and images) runs on the default device in this process. The batches are the same either way."""
    inputs: tuple[str, ...] = INPUTS
    """The model inputs built (``INPUTS``): an encoder's features need only its own, and a split's images
    are most of what a point encoder's loader would otherwise read, convert and move between processes;
    the labels and targets come either way."""

    def __post_init__(self):
        b = self.batch_size
        if isinstance(b, bool) or not isinstance(b, (int, np.integer)) or b < 1:
            raise ValueError(f"batch_size must be a positive int, got {b!r}")
        if self.split not in SPLITS:
            raise ValueError(f"split must be one of {tuple(SPLITS)}, got {self.split!r}")
        if self.caption_style not in language.STYLES:
            raise ValueError(f"caption_style must be one of {language.STYLES}, got {self.caption_style!r}")
        if self.num_paraphrases < 1:
            raise ValueError(f"num_paraphrases must be >= 1, got {self.num_paraphrases!r}")
        if self.max_text_length < 2:
            raise ValueError(f"max_text_length must be >= 2, got {self.max_text_length!r}")
        if self.prefetch < 0:
            raise ValueError(f"prefetch must be >= 0, got {self.prefetch!r}")
        if self.workers < -1:
            raise ValueError(f"workers must be >= 0, or -1 for all cores but two; got {self.workers!r}")
        inputs = tuple(self.inputs) if isinstance(self.inputs, (tuple, list)) else None
        if inputs is None or any(i not in INPUTS for i in inputs) or len(set(inputs)) != len(inputs):
            raise ValueError(f"inputs must be distinct names from {INPUTS}, got {self.inputs!r}")
        object.__setattr__(self, "inputs", inputs)
        if not isinstance(self.augment, AugmentConfig):
            raise ValueError(f"augment must be an AugmentConfig, got {type(self.augment).__name__}")
        if self.drop_last is None:
            object.__setattr__(self, "drop_last", self.split == "train")


def unit_rest_frames(metadata: dict, lattice_rest: np.ndarray, root="dataset") -> np.ndarray:
    """The rest frame (U, N, 3) mm of each sensor unit of a dataset (its metadata's ``sensor_units``).
    A dataset written before the units were recorded has one unit at the lattice ``lattice_rest``,
    unless it is a real-proxy dataset: its frames need their units' own rest frames."""
    units = metadata.get("sensor_units")
    if units is None:
        if (metadata.get("config") or {}).get("real_proxy"):
            raise ValueError(f"{root}: a real-proxy dataset without its sensor units' rest frames (metadata 'sensor_units'), "
                             "so its displacements cannot be measured against them: generate it again")
        return np.asarray(lattice_rest, np.float32)[None]
    try:
        frames = [np.asarray(unit["marker_rest"], np.float32) for unit in units]
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{root}: metadata 'sensor_units' lacks a unit's rest frame 'marker_rest' ({type(e).__name__}: {e})") from None
    shapes = [frame.shape for frame in frames]
    if not frames or any(shape != np.shape(lattice_rest) for shape in shapes):
        raise ValueError(f"{root}: the sensor units' rest frames have shapes {shapes}, expected at least one, each "
                         f"{np.shape(lattice_rest)} like marker_rest")
    return np.stack(frames)


def markers_on_lattice(markers: np.ndarray, units: np.ndarray, rest_frames: np.ndarray, lattice_rest: np.ndarray) -> np.ndarray:
    """Stored ``markers`` (B, N, 3) mm of frames taken by sensor ``units`` (B,) with rest frames
    ``rest_frames`` (U, N, 3), as deformed markers on the lattice ``lattice_rest`` (N, 3): the lattice
    plus each frame's displacement from its own unit's rest frame. The loader's one displacement rule."""
    units = checked_units(units, rest_frames.shape[0])
    return (lattice_rest + (markers - rest_frames[units])).astype(np.float32)


def checked_units(units, count: int) -> np.ndarray:
    """Sensor unit indices ``units`` as int64 (B,), each in [0, ``count``), or a ValueError naming the bad ones."""
    units = np.asarray(units, np.int64).reshape(-1)
    bad = (units < 0) | (units >= count)
    if bad.any():
        raise ValueError(f"sensor unit(s) {sorted(set(units[bad].tolist()))} out of range: the dataset records {count} unit(s)")
    return units


def caption_hash(text: str) -> int:
    """Stable signed 64-bit hash of a caption (blake2b, 8 bytes): equal texts, equal ids."""
    return int.from_bytes(hashlib.blake2b(text.encode("utf-8"), digest_size=8).digest(), "little", signed=True)


class TactileLoader:
    """Batches of unified clouds, images, tokenised captions and targets from a dataset (module notes).

    ``tokenizer`` encodes the captions (``encode_batch(texts, max_length)``, e.g.
    ``text.tokenizer.TextTokenizer``); it is required unless ``config.captions`` is False."""

    def __init__(self, dataset_or_root: Dataset | str | os.PathLike, config: LoaderConfig = LoaderConfig(), tokenizer=None):
        if config.captions and tokenizer is None:
            raise ValueError(
                "a loader with captions needs a tokenizer: pass tokenizer= (e.g. "
                "fgcltp_jax.text.tokenizer.TextTokenizer.from_pretrained(), the MiniLM tower's), "
                "or set captions=False"
            )
        self.dataset = dataset_or_root if isinstance(dataset_or_root, Dataset) else open_dataset(dataset_or_root)
        self.dataset.verify(cached=True)  # nothing corrupt trains: every file's sha256, once (data.store)
        self.config = config
        self.tokenizer = tokenizer
        ds = self.dataset
        names = {f.name for f in ds.fields}
        missing = [f for f in _READ_FIELDS + ("split",) if f not in names]
        if missing:
            raise ValueError(f"{ds.root}: dataset lacks field(s) {missing} the loader reads")
        md = ds.metadata
        try:
            rest = np.asarray(md["marker_rest"], np.float32)
            profile = md["profile"]
            self.image_size: tuple[int, int] = (int(profile["image_size"][0]), int(profile["image_size"][1]))
            grid, cell = profile["grid"], float(profile["cell_size"])
        except (KeyError, TypeError, IndexError) as e:
            raise ValueError(f"{ds.root}: metadata lacks marker_rest / profile ({type(e).__name__}: {e})") from None
        self.face: tuple[float, float] = (int(grid[1]) * cell, int(grid[0]) * cell)  # (x width, y height) mm
        if rest.ndim != 2 or rest.shape[1] != 3:
            raise ValueError(f"{ds.root}: marker_rest has shape {rest.shape}, expected (N, 3)")
        self.lattice = augment.Lattice.from_rest(rest)
        self.rest_frames = unit_rest_frames(md, self.lattice.rest, ds.root)
        # Where every unit's rest is the lattice (a clean dataset), the stored markers are the clouds' input as they are.
        self._rebase = not all(np.array_equal(r, self.lattice.rest) for r in self.rest_frames)
        if self._rebase and "sensor_unit" not in names:
            raise ValueError(f"{ds.root}: the dataset records {self.rest_frames.shape[0]} sensor unit(s) with their own rest frames "
                             "but no 'sensor_unit' field saying which took each frame")
        wanted = {"markers": "points" in config.inputs, "image": "image" in config.inputs}
        self._read_fields = tuple(f for f in _READ_FIELDS if wanted.get(f, True)) + (("sensor_unit",) if self._rebase and wanted["markers"] else ())

        # Shard offsets and the split field, one shard at a time (only the small split and unit columns are read).
        counts, splits = [], []
        for p in range(ds.num_finished_shards):
            shard = ds.shard(p)
            split = np.asarray(shard["split"])
            counts.append(split.shape[0])
            splits.append(split)
            if "sensor_unit" in names:
                try:  # a bad unit index is named when the loader opens, not in the middle of an epoch
                    checked_units(shard["sensor_unit"], self.rest_frames.shape[0])
                except ValueError as e:
                    raise ValueError(f"{ds.root}: shard {p}: {e}") from None
        self._offsets = np.cumsum([0] + counts).astype(np.int64)
        split_all = np.concatenate(splits) if splits else np.zeros(0, np.int8)
        want = SPLITS[config.split]
        selected = np.arange(split_all.shape[0], dtype=np.int64)
        if want is not None:
            selected = selected[split_all == want]
        if selected.size == 0:
            raise ValueError(f"{ds.root}: split {config.split!r} has no samples ({split_all.shape[0]} samples in all)")
        if config.drop_last and config.batch_size > selected.size:
            raise ValueError(
                f"batch_size {config.batch_size} is larger than split {config.split!r} ({selected.size} samples) "
                "with drop_last: an epoch would have no batch"
            )
        self.indices = selected
        self._read_lock = threading.Lock()  # the store's shard cache is not thread-safe
        self._pool: WorkerPool | None = None

    # -- sizes

    @property
    def rest(self) -> np.ndarray:
        """The rest marker lattice (N, 3) mm (the dataset's ``marker_rest``; the units' own rest frames
        are ``rest_frames``)."""
        return self.lattice.rest

    @property
    def num_markers(self) -> int:
        return self.lattice.num_markers

    @property
    def num_samples(self) -> int:
        """Samples of the selected split."""
        return int(self.indices.size)

    @property
    def steps_per_epoch(self) -> int:
        n, b = self.num_samples, self.config.batch_size
        return n // b if self.config.drop_last else math.ceil(n / b)

    def __len__(self) -> int:
        return self.steps_per_epoch

    # -- iteration

    def order(self, epoch: int, seed: int | None = None) -> np.ndarray:
        """The global sample indices of ``epoch`` in batch order (before drop_last); ``seed``: another
        seed than the config's."""
        if self.config.shuffle:
            return np.random.default_rng([self._seed(seed), int(epoch)]).permutation(self.indices)
        return self.indices.copy()

    def _seed(self, seed: int | None) -> int:
        return int(self.config.seed if seed is None else seed)

    def epoch(self, epoch: int, start: int = 0, seeds: tuple[int, ...] | None = None) -> Iterator[dict[str, np.ndarray]]:
        """The batches of one epoch, from batch ``start`` on (resuming mid-epoch without building the
        skipped batches; batch ``k`` is the same whatever ``start``). With ``prefetch`` > 0 a
        ``PrefetchIterator`` (close it, or use ``with``, to stop early; dropping it works too).

        ``seeds``: the batches of these seeds together, every array stacked on a new leading axis (row
        k is seed ``seeds[k]``'s batch, as a loader of that seed gives it)."""
        epoch, start = int(epoch), int(start)
        if epoch < 0:
            raise ValueError(f"epoch must be >= 0, got {epoch}")
        if start < 0:
            raise ValueError(f"start must be >= 0, got {start}")
        if seeds is not None:
            seeds = tuple(int(s) for s in seeds)
            if not seeds or len(set(seeds)) != len(seeds):
                raise ValueError(f"seeds must be distinct and at least one, got {seeds}")
        if self.config.prefetch > 0:
            return PrefetchIterator(functools.partial(self._batches, epoch, start, seeds), self.config.prefetch)
        return self._batches(epoch, start, seeds)

    def __iter__(self) -> Iterator[dict[str, np.ndarray]]:
        return self.epoch(0)

    def _batches(self, epoch: int, start: int = 0, seeds: tuple[int, ...] | None = None) -> Iterator[dict[str, np.ndarray]]:
        each = (self._seed(None),) if seeds is None else seeds
        orders = [self.order(epoch, s) for s in each]
        b = self.config.batch_size
        # Step-major, seed-minor: the host halves of one step's seeds are consecutive calls.
        calls = ((order[step * b:(step + 1) * b], epoch, s) for step in range(start, self.steps_per_epoch) for order, s in zip(orders, each))
        pool = self._worker_pool()
        if pool is None and seeds is None:
            for step in range(start, self.steps_per_epoch):
                yield self.batch(orders[0][step * b:(step + 1) * b], epoch)
            return
        if pool is None:
            halves = (self._host_batch(self._check_indices(idx), e, s) for idx, e, s in calls)
        else:
            halves = pool.map(calls)
        with contextlib.closing(halves):
            group = []
            for host in halves:
                group.append(host)
                if len(group) == len(each):
                    yield self._finish_batch(host) if seeds is None else self._finish_seeds(group)
                    group = []

    def _finish_seeds(self, hosts: list[dict[str, np.ndarray]]) -> dict:
        """The array half of several seeds' host halves in one call (one device program for all of
        them), split back into a leading seed axis."""
        n = len(hosts)
        joined = self._finish_batch({k: np.concatenate([h[k] for h in hosts]) for k in hosts[0]})
        return {k: v.reshape(n, v.shape[0] // n, *v.shape[1:]) for k, v in joined.items()}

    def _worker_pool(self) -> WorkerPool | None:
        """The batch-building processes, started on first use and kept until ``close``."""
        processes = resolve_workers(self.config.workers)
        if processes == 0:
            return None
        if self._pool is None:
            config = dataclasses.replace(self.config, workers=0, prefetch=0)
            self._pool = WorkerPool(processes, functools.partial(_host_batch_builder, str(self.dataset.root), config, self.tokenizer))
        return self._pool

    def start_workers(self) -> None:
        """Start the batch-building processes now, in the background (no-op without workers): a caller that
        builds a model next has them ready for its first epoch instead of waiting for their start then."""
        pool = self._worker_pool()
        if pool is not None:
            pool.start()

    def close(self) -> None:
        """Stop the batch-building processes, if any (a later epoch starts them again)."""
        if self._pool is not None:
            self._pool.close()
            self._pool = None

    # -- one batch

    def batch(self, indices, epoch: int = 0, seed: int | None = None) -> dict[str, np.ndarray]:
        """The batch of global sample ``indices`` (any of the dataset's, in this order) as ``epoch``
        builds them: the same paraphrases and augmentation as in ``epoch(epoch)``."""
        idx = self._check_indices(indices)
        return self._finish_batch(self._host_batch(idx, int(epoch), seed))

    def captions(self, indices, epoch: int = 0, seed: int | None = None) -> list[str]:
        """The caption texts of global sample ``indices`` as ``epoch`` would give them (for inspection)."""
        idx = self._check_indices(indices)
        raw = self._read(idx)
        para, angle, _ = self._sample_randomness(idx, epoch, seed)
        augment.rotate_labels(raw, angle, self.image_size, self.face)
        return self._captions(raw, idx, para, seed)

    def _check_indices(self, indices) -> np.ndarray:
        idx = np.asarray(indices, np.int64).reshape(-1)
        total = int(self._offsets[-1])
        if idx.size and (idx.min() < 0 or idx.max() >= total):
            raise IndexError(f"{self.dataset.root}: sample indices must lie in [0, {total}), got {idx.min()}..{idx.max()}")
        return idx

    def _read(self, idx: np.ndarray) -> dict[str, np.ndarray]:
        """The stored fields of global indices ``idx`` (batch order), gathered shard by shard."""
        specs = {f.name: f for f in self.dataset.fields}
        out = {n: np.empty((idx.size, *specs[n].shape), specs[n].dtype) for n in self._read_fields}
        pos = np.searchsorted(self._offsets, idx, side="right") - 1
        with self._read_lock:
            for p in np.unique(pos):
                rows = np.nonzero(pos == p)[0]
                local = idx[rows] - self._offsets[p]
                sort = np.argsort(local, kind="stable")  # ascending reads of the memory map
                rows, local = rows[sort], local[sort]
                shard = self.dataset.shard(int(p))
                for n in self._read_fields:
                    out[n][rows] = shard[n][local]
        return out

    def _sample_randomness(self, idx: np.ndarray, epoch: int, seed: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(paraphrase index (B,), rotation rad (B,), kept markers (B, N)) from (seed, epoch, index)."""
        cfg, aug = self.config, self.config.augment
        n = self.num_markers
        n_drop = aug.dropped_markers(n)
        para = np.zeros(idx.size, np.int64)
        angle = np.zeros(idx.size, np.float64)
        keep = np.ones((idx.size, n), bool)
        for i, index in enumerate(idx.tolist()):
            rng = np.random.default_rng([self._seed(seed), int(epoch), int(index)])
            k = int(rng.integers(cfg.num_paraphrases))
            u = float(rng.uniform(-1.0, 1.0))
            para[i] = k if cfg.paraphrases else 0
            angle[i] = aug.rotation_rad(u)
            if n_drop > 0:
                keep[i, rng.choice(n, n_drop, replace=False)] = False
        return para, angle, keep

    def _captions(self, raw: dict[str, np.ndarray], idx: np.ndarray, para: np.ndarray, seed: int | None = None) -> list[str]:
        cfg = self.config
        texts = []
        for i, index in enumerate(idx.tolist()):
            record = {k: raw[k][i] for k in labels.LABEL_FIELDS}
            if cfg.paraphrases:
                pool_seed = self._seed(seed) * 1_000_003 + int(index)
                texts.append(language.describe_sample(
                    record, cfg.caption_style, self.image_size, paraphrase=int(para[i]), seed=pool_seed
                ))
            else:
                texts.append(language.describe(record, cfg.caption_style, self.image_size))
        return texts

    def _host_batch(self, idx: np.ndarray, epoch: int, seed: int | None = None) -> dict[str, np.ndarray]:
        """The host half of a batch (reads, randomness, labels, captions, tokens: numpy and Python,
        what worker processes do); the stored markers and image ride along for ``_finish_batch``."""
        cfg = self.config
        raw = self._read(idx)
        para, angle, keep = self._sample_randomness(idx, epoch, seed)
        angle = augment.rotate_labels(raw, angle, self.image_size, self.face)
        tgt, valid = target_rules.targets_from_labels(raw, self.image_size)
        batch: dict[str, np.ndarray] = {"targets": tgt, "target_valid": valid}
        if cfg.captions:
            texts = self._captions(raw, idx, para, seed)
            tokens = self.tokenizer.encode_batch(texts, max_length=cfg.max_text_length)
            batch.update(
                input_ids=np.asarray(tokens["input_ids"], np.int32),
                attention_mask=np.asarray(tokens["attention_mask"], np.int32),
                caption_id=np.array([caption_hash(t) for t in texts], np.int64),
            )
        for key in STORED_LABELS:
            batch[key] = np.ascontiguousarray(raw[key])
        batch["index"] = idx.astype(np.int64)
        batch["rotation_deg"] = np.rad2deg(angle).astype(np.float32)
        batch["_angle"] = angle.astype(np.float32)
        if "points" in cfg.inputs:
            markers = raw["markers"]
            batch["_markers"] = markers_on_lattice(markers, raw["sensor_unit"], self.rest_frames, self.lattice.rest) if self._rebase else markers
            batch["_keep"] = keep
        if "image" in cfg.inputs:
            batch["_image"] = raw["image"]
        return batch

    def _finish_batch(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The array half: rotate, drop and unify the marker clouds, rotate the images. JAX on the
        default device, in the process that trains: the cloud's k-nearest search is cheap on an
        accelerator and was most of a batch's cost on CPU cores (docs/results.md)."""
        cfg = self.config
        batch = dict(batch)
        angle = batch.pop("_angle")
        built = {}
        if "points" in cfg.inputs:
            built["points"] = augment.clouds(self.lattice, batch.pop("_markers"), batch.pop("_keep"), angle, cfg.displacement_channels)
        if "image" in cfg.inputs:
            built["image"] = augment.images(batch.pop("_image"), angle, cfg.augment, self.image_size, self.face)
        return {**built, **batch}


def _host_batch_builder(root: str, config: LoaderConfig, tokenizer):
    """In a worker process: a loader of ``root`` and its host-half function (``prefetch.WorkerPool``)."""
    return TactileLoader(root, config, tokenizer=tokenizer)._host_batch


__all__ = [
    "BATCH_LABELS", "SPLITS", "STORED_LABELS", "LoaderConfig", "TactileLoader", "caption_hash", "checked_units", "markers_on_lattice",
    "unit_rest_frames",
]
