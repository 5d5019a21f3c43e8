"""Streams a generated dataset (``data.store``) as fixed-shape numpy batches for pretraining.

One batch of ``TactileLoader.epoch(e)`` (B = batch size, L = ``max_text_length``,
K = ``len(targets.REGRESSION_TARGETS)``, N = markers of the profile):

=================== ============== ======== =======================================================
key                 shape          dtype    meaning
=================== ============== ======== =======================================================
``points``          (B, 529, C)    float32  unified cloud (``sensor.unified.unify``), C = 3, or 6 with
                                            ``displacement_channels`` (xyz, then displacement / 10 mm)
``image``           (B, H, W, 3)   float32  tactile image in [0, 1]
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
``shape``           (B,)           int16    index into ``vocab.SHAPE_CLASSES``
``texture``         (B,)           int16    index into ``vocab.TEXTURE_CLASSES``
``texture_valid``   (B,)           bool
``object``          (B,)           int16    object id
``index``           (B,)           int64    global sample index in the dataset
``rotation_deg``    (B,)           float32  in-plane rotation applied to this sample (0 without)
=================== ============== ======== =======================================================

Sampling. The ``split`` field selects the samples (``"train"`` = 0, ``"test"`` = 1, ``"all"``). With
``shuffle`` an epoch is the permutation ``default_rng([seed, epoch])`` of the selected indices, so the
same (seed, epoch) gives identical batches and epochs differ; each batch is read shard by shard from
the memory-mapped store (never the whole dataset). Per-sample randomness (paraphrase choice, rotation,
marker dropout) comes from ``default_rng([seed, epoch, index])``, independent of the batch size.

Captions. ``language.describe_sample`` of the (augmented) labels in ``caption_style``. With
``paraphrases`` each sample has a fixed pool of ``num_paraphrases`` phrasings (seeded by the loader
seed and the sample index) and every epoch picks one of them at random; without, the base description.

Augmentation (``AugmentConfig``), training-time only:

* ``marker_dropout``: that fraction of the markers (rounded, at most N - 4) is marked lost (NaN) before
  unifying; ``unify`` interpolates from the remaining ones.
* ``rotation_deg``: an in-plane rotation by phi ~ U[-rotation_deg, rotation_deg] (or exactly
  ``rotation_deg`` with ``fixed_rotation``) about the face centre (the sensor-frame origin), applied to
  the rest *and* deformed markers, so it rotates the displacement field. The labels follow:
  ``slide_deg + phi`` (mod 360), ``axis_deg + phi`` (mod 180), ``position_px`` rotated about the image
  centre (in millimetres, so a non-square face is handled) and ``position_region`` recomputed from it;
  the image is rotated too (bilinear, edge pixels replicated) unless ``rotate_image=False``. Depth,
  twist sign, shape and texture are rotation invariant. **Rule for positions leaving the image:** a
  sample whose rotated contact centroid would fall outside the image is *not rotated* (phi = 0 for it,
  reported in ``rotation_deg``); labels are never clamped. Markers whose rotated rest position leaves
  the rest lattice's box are dropped (the unified frame stays the face's: its normalising box is pinned
  to the unrotated lattice by two anchor points that carry no displacement). ``area`` is kept: a
  contact near a corner may lose a little of its patch to that crop at non-right angles.
"""

from __future__ import annotations

import collections
import concurrent.futures
import dataclasses
import functools
import hashlib
import math
import multiprocessing
import os
import queue
import threading
from collections.abc import Callable, Iterator

import jax
import jax.numpy as jnp
import numpy as np

from fgcltp_jax.data import language, targets as target_rules
from fgcltp_jax.data.labels import REGION_GRID
from fgcltp_jax.data.store import Dataset, open_dataset
from fgcltp_jax.sensor.unified import DISPLACEMENT_UNIT_MM, unify

SPLITS: dict[str, int | None] = {"train": 0, "test": 1, "all": None}

# Stored fields a batch reads (the heavy ones: markers and image).
_LABEL_FIELDS = (
    "depth", "area", "position_px", "position_valid", "position_region", "axis_deg", "axis_valid",
    "slide_deg", "slide_valid", "twist_sign", "twist_valid", "shape", "texture", "texture_valid", "object",
)
_READ_FIELDS = ("markers", "image") + _LABEL_FIELDS
_MIN_KEPT_MARKERS = 4
_INSIDE_TOL_MM = 1e-3


@dataclasses.dataclass(frozen=True)
class AugmentConfig:
    marker_dropout: float = 0.0
    """Fraction of markers marked lost before unifying, in [0, 1)."""
    rotation_deg: float = 0.0
    """Maximum in-plane rotation (degrees, in [0, 180]) about the face centre."""
    fixed_rotation: bool = False
    """Rotate every sample by exactly ``rotation_deg`` (tests, ablations) instead of a uniform draw."""
    rotate_image: bool = True
    """Rotate the tactile image with the markers (keeps image, cloud and labels consistent)."""

    def __post_init__(self):
        if not 0.0 <= float(self.marker_dropout) < 1.0:
            raise ValueError(f"marker_dropout must lie in [0, 1), got {self.marker_dropout!r}")
        if not 0.0 <= float(self.rotation_deg) <= 180.0:
            raise ValueError(f"rotation_deg must lie in [0, 180], got {self.rotation_deg!r}")

    @property
    def rotates(self) -> bool:
        return float(self.rotation_deg) > 0.0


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
        if not isinstance(self.augment, AugmentConfig):
            raise ValueError(f"augment must be an AugmentConfig, got {type(self.augment).__name__}")
        if self.drop_last is None:
            object.__setattr__(self, "drop_last", self.split == "train")


def caption_hash(text: str) -> int:
    """Stable signed 64-bit hash of a caption (blake2b, 8 bytes): equal texts, equal ids."""
    return int.from_bytes(hashlib.blake2b(text.encode("utf-8"), digest_size=8).digest(), "little", signed=True)


# ------------------------------------------------------------------------------------------- jitted parts


@functools.lru_cache(maxsize=16)
def _points_fn(displacement_channels: bool) -> Callable:
    """jit(vmap(rotate + drop + unify)); jax.jit keeps one compiled program per batch shape."""

    def one(rest, markers, keep, angle, anchors, box_lo, box_hi):
        c, s = jnp.cos(angle), jnp.sin(angle)
        rot = jnp.array([[c, -s], [s, c]], jnp.float32)

        def rotate(p):
            return jnp.concatenate([p[:, :2] @ rot.T, p[:, 2:]], axis=-1)

        rest_r, deformed_r = rotate(rest), rotate(markers)
        inside = jnp.all((rest_r[:, :2] >= box_lo - _INSIDE_TOL_MM) & (rest_r[:, :2] <= box_hi + _INSIDE_TOL_MM), axis=-1)
        rest_r = jnp.where(inside[:, None], rest_r, jnp.nan)
        deformed_r = jnp.where((inside & keep)[:, None], deformed_r, jnp.nan)
        # The anchors pin the normalising box to the unrotated lattice; NaN deformed: never interpolated from.
        rest_all = jnp.concatenate([rest_r, anchors], axis=0)
        deformed_all = jnp.concatenate([deformed_r, jnp.full_like(anchors, jnp.nan)], axis=0)
        cloud = unify(rest_all, deformed_all)
        if displacement_channels:
            return jnp.concatenate([cloud.points, cloud.displacement / DISPLACEMENT_UNIT_MM], axis=-1)
        return cloud.points

    return jax.jit(jax.vmap(one, in_axes=(None, 0, 0, 0, None, None, None)))


@functools.lru_cache(maxsize=16)
def _image_fn(image_size: tuple[int, int], face: tuple[float, float]) -> Callable:
    """jit(vmap(rotate one uint8 image by ``angle`` about its centre)), bilinear, edges replicated."""
    h, w = image_size
    fx, fy = face
    u = (np.arange(w) + 0.5) * fx / w - 0.5 * fx
    v = 0.5 * fy - (np.arange(h) + 0.5) * fy / h
    xx, yy = np.meshgrid(u, v)
    pix = jnp.asarray(np.stack([xx, yy], axis=-1), jnp.float32)  # (H, W, 2) pixel centres, mm

    def one(image, angle):
        img = image.astype(jnp.float32) / 255.0
        c, s = jnp.cos(angle), jnp.sin(angle)
        # source of output point p' is R^T p'
        sx = c * pix[..., 0] + s * pix[..., 1]
        sy = -s * pix[..., 0] + c * pix[..., 1]
        col = jnp.clip((sx / fx + 0.5) * w - 0.5, 0.0, w - 1.0)
        row = jnp.clip((0.5 - sy / fy) * h - 0.5, 0.0, h - 1.0)
        c0 = jnp.clip(jnp.floor(col), 0, w - 2).astype(jnp.int32)
        r0 = jnp.clip(jnp.floor(row), 0, h - 2).astype(jnp.int32)
        tc = (col - c0)[..., None]
        tr = (row - r0)[..., None]
        top = img[r0, c0] * (1 - tc) + img[r0, c0 + 1] * tc
        bottom = img[r0 + 1, c0] * (1 - tc) + img[r0 + 1, c0 + 1] * tc
        out = jnp.clip(top * (1 - tr) + bottom * tr, 0.0, 1.0)
        return jnp.where(angle == 0.0, img, out)

    return jax.jit(jax.vmap(one))


# --------------------------------------------------------------------------------------------- prefetch


def _worker(make_iter: Callable[[], Iterator], q: queue.Queue, stop: threading.Event) -> None:
    def put(item) -> bool:
        while not stop.is_set():
            try:
                q.put(item, timeout=0.05)
                return True
            except queue.Full:
                continue
        return False

    try:
        it = make_iter()
        try:
            for batch in it:
                if not put(("item", batch)):
                    return
        finally:
            close = getattr(it, "close", None)
            if close is not None:
                close()
        put(("end", None))
    except BaseException as e:  # noqa: BLE001 - handed to the consumer, which re-raises it
        put(("error", e))


class PrefetchIterator(Iterator[dict[str, np.ndarray]]):
    """Runs ``make_iter()`` in a daemon thread, ``depth`` items ahead through a bounded queue.

    An exception in the worker is re-raised by ``__next__``. ``close()`` (also on ``with`` exit and on
    garbage collection) stops and joins the thread. The worker holds no reference to this object, so
    dropping the iterator is enough to end it.
    """

    def __init__(self, make_iter: Callable[[], Iterator], depth: int):
        self._queue: queue.Queue = queue.Queue(maxsize=max(1, int(depth)))
        self._stop = threading.Event()
        self._done = False
        self._thread = threading.Thread(
            target=_worker, args=(make_iter, self._queue, self._stop), name="TactileLoader-prefetch", daemon=True
        )
        self._thread.start()

    def __iter__(self) -> PrefetchIterator:
        return self

    def __next__(self) -> dict[str, np.ndarray]:
        if self._done:
            raise StopIteration
        while True:
            try:
                kind, payload = self._queue.get(timeout=0.1)
                break
            except queue.Empty:
                if not self._thread.is_alive() and self._queue.empty():
                    self.close()
                    raise RuntimeError("TactileLoader prefetch thread died without a result") from None
        if kind == "item":
            return payload
        self.close()
        if kind == "error":
            raise payload
        raise StopIteration

    def close(self, timeout: float = 60.0) -> None:
        self._done = True
        self._stop.set()
        while True:  # free the worker if it is blocked on a full queue
            try:
                self._queue.get_nowait()
            except queue.Empty:
                break
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout)

    def __enter__(self) -> PrefetchIterator:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass


# ----------------------------------------------------------------------------------------------- loader


class TactileLoader:
    """Batches of unified clouds, images, tokenised captions and targets from a dataset (module notes)."""

    def __init__(self, dataset_or_root: Dataset | str | os.PathLike, config: LoaderConfig = LoaderConfig(), tokenizer=None):
        self.dataset = dataset_or_root if isinstance(dataset_or_root, Dataset) else open_dataset(dataset_or_root)
        self.dataset.verify(cached=True)  # nothing corrupt trains: every file's sha256, once (data.store)
        self.config = config
        ds = self.dataset
        names = {f.name for f in ds.fields}
        missing = [f for f in _READ_FIELDS + ("split",) if f not in names]
        if missing:
            raise ValueError(f"{ds.root}: dataset lacks field(s) {missing} the loader reads")
        md = ds.metadata
        try:
            self.rest = np.asarray(md["marker_rest"], np.float32)
            profile = md["profile"]
            self.image_size: tuple[int, int] = (int(profile["image_size"][0]), int(profile["image_size"][1]))
            grid, cell = profile["grid"], float(profile["cell_size"])
        except (KeyError, TypeError, IndexError) as e:
            raise ValueError(f"{ds.root}: metadata lacks marker_rest / profile ({type(e).__name__}: {e})") from None
        self.face: tuple[float, float] = (int(grid[1]) * cell, int(grid[0]) * cell)  # (x width, y height) mm
        if self.rest.ndim != 2 or self.rest.shape[1] != 3:
            raise ValueError(f"{ds.root}: marker_rest has shape {self.rest.shape}, expected (N, 3)")
        self.num_markers = self.rest.shape[0]
        self._box_lo = self.rest[:, :2].min(axis=0)
        self._box_hi = self.rest[:, :2].max(axis=0)
        self._anchors = np.array([[*self._box_lo, 0.0], [*self._box_hi, 0.0]], np.float32)

        # Shard offsets and the split field, one shard at a time (only the small split column is read).
        counts, splits = [], []
        for p in range(ds.num_finished_shards):
            split = np.asarray(ds.shard(p)["split"])
            counts.append(split.shape[0])
            splits.append(split)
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
        self._tokenizer = tokenizer
        if config.captions:
            self.tokenizer  # noqa: B018  (load it now: a missing tokenizer fails here, not mid-epoch)
        self._pool: concurrent.futures.ProcessPoolExecutor | None = None

    # -- sizes

    @property
    def tokenizer(self):
        """The caption tokenizer (the installed MiniLM's unless one was given), loaded on first use."""
        if self._tokenizer is None:
            from fgcltp_jax.models.tokenizer import TextTokenizer

            self._tokenizer = TextTokenizer.from_pretrained()
        return self._tokenizer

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

    def order(self, epoch: int) -> np.ndarray:
        """The global sample indices of ``epoch`` in batch order (before drop_last)."""
        if self.config.shuffle:
            return np.random.default_rng([int(self.config.seed), int(epoch)]).permutation(self.indices)
        return self.indices.copy()

    def epoch(self, epoch: int, start: int = 0) -> Iterator[dict[str, np.ndarray]]:
        """The batches of one epoch, from batch ``start`` on (resuming mid-epoch without building the
        skipped batches; batch ``k`` is the same whatever ``start``). With ``prefetch`` > 0 a
        ``PrefetchIterator`` (close it, or use ``with``, to stop early; dropping it works too)."""
        epoch, start = int(epoch), int(start)
        if epoch < 0:
            raise ValueError(f"epoch must be >= 0, got {epoch}")
        if start < 0:
            raise ValueError(f"start must be >= 0, got {start}")
        if self.config.prefetch > 0:
            return PrefetchIterator(functools.partial(self._batches, epoch, start), self.config.prefetch)
        return self._batches(epoch, start)

    def __iter__(self) -> Iterator[dict[str, np.ndarray]]:
        return self.epoch(0)

    def _batches(self, epoch: int, start: int = 0) -> Iterator[dict[str, np.ndarray]]:
        order = self.order(epoch)
        b = self.config.batch_size
        steps = range(start, self.steps_per_epoch)
        pool = self._worker_pool()
        if pool is None:
            for step in steps:
                yield self._build_batch(order[step * b:(step + 1) * b], epoch)
            return
        # Keep two batches a worker in flight and hand them out in order.
        window: collections.deque = collections.deque()
        try:
            for step in steps:
                window.append(pool.submit(_host_batch_in_worker, order[step * b:(step + 1) * b], epoch))
                if len(window) >= 2 * self._num_workers:
                    yield self._finish_batch(window.popleft().result())
            while window:
                yield self._finish_batch(window.popleft().result())
        finally:
            for future in window:
                future.cancel()

    @property
    def _num_workers(self) -> int:
        n = self.config.workers
        return max((os.cpu_count() or 3) - 2, 1) if n == -1 else n

    def _worker_pool(self) -> concurrent.futures.ProcessPoolExecutor | None:
        """The batch-building processes, started on first use and kept until ``close``."""
        if self._num_workers == 0:
            return None
        if self._pool is None:
            config = dataclasses.replace(self.config, workers=0, prefetch=0)
            self._pool = concurrent.futures.ProcessPoolExecutor(
                self._num_workers,
                mp_context=multiprocessing.get_context("spawn"),
                initializer=_init_worker,
                initargs=(str(self.dataset.root), config, self._tokenizer if not config.captions else self.tokenizer),
            )
        return self._pool

    def close(self) -> None:
        """Stop the batch-building processes, if any (a later epoch starts them again)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def __del__(self):
        pool = getattr(self, "_pool", None)
        if pool is not None:
            pool.shutdown(wait=False, cancel_futures=True)

    # -- one batch

    def _read(self, idx: np.ndarray) -> dict[str, np.ndarray]:
        """The stored fields of global indices ``idx`` (batch order), gathered shard by shard."""
        specs = {f.name: f for f in self.dataset.fields}
        out = {n: np.empty((idx.size, *specs[n].shape), specs[n].dtype) for n in _READ_FIELDS}
        pos = np.searchsorted(self._offsets, idx, side="right") - 1
        with self._read_lock:
            for p in np.unique(pos):
                rows = np.nonzero(pos == p)[0]
                local = idx[rows] - self._offsets[p]
                sort = np.argsort(local, kind="stable")  # ascending reads of the memory map
                rows, local = rows[sort], local[sort]
                shard = self.dataset.shard(int(p))
                for n in _READ_FIELDS:
                    out[n][rows] = shard[n][local]
        return out

    def _sample_randomness(self, idx: np.ndarray, epoch: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(paraphrase index (B,), rotation rad (B,), kept markers (B, N)) from (seed, epoch, index)."""
        cfg, aug = self.config, self.config.augment
        n = self.num_markers
        n_drop = min(int(round(aug.marker_dropout * n)), n - _MIN_KEPT_MARKERS)
        para = np.zeros(idx.size, np.int64)
        angle = np.zeros(idx.size, np.float64)
        keep = np.ones((idx.size, n), bool)
        for i, index in enumerate(idx.tolist()):
            rng = np.random.default_rng([int(cfg.seed), int(epoch), int(index)])
            k = int(rng.integers(cfg.num_paraphrases))
            u = float(rng.uniform(-1.0, 1.0))
            para[i] = k if cfg.paraphrases else 0
            if aug.rotates:
                angle[i] = np.deg2rad(aug.rotation_deg if aug.fixed_rotation else aug.rotation_deg * u)
            if n_drop > 0:
                keep[i, rng.choice(n, n_drop, replace=False)] = False
        return para, angle, keep

    def _rotate_labels(self, raw: dict[str, np.ndarray], angle: np.ndarray) -> np.ndarray:
        """Rotate the position / axis / slide labels of ``raw`` in place; returns the angles applied
        (0 where the rotated centroid would leave the image: such samples are not rotated)."""
        h, w = self.image_size
        fx, fy = self.face
        pos = raw["position_px"].astype(np.float64)
        valid = raw["position_valid"].astype(bool)
        x = (pos[:, 0] / w - 0.5) * fx
        y = (0.5 - pos[:, 1] / h) * fy
        c, s = np.cos(angle), np.sin(angle)
        u_new = ((c * x - s * y) / fx + 0.5) * w
        v_new = (0.5 - (s * x + c * y) / fy) * h
        inside = (u_new >= 0) & (u_new <= w) & (v_new >= 0) & (v_new <= h)
        angle = np.where(valid & ~inside, 0.0, angle)
        turned = angle != 0.0
        if not turned.any():
            return angle
        deg = np.rad2deg(angle)
        move = turned & valid
        new_pos = np.stack([u_new, v_new], axis=-1)
        raw["position_px"] = np.where(move[:, None], new_pos, pos).astype(np.float32)
        col = np.clip(np.floor(u_new / w * REGION_GRID), 0, REGION_GRID - 1)
        row = np.clip(np.floor(v_new / h * REGION_GRID), 0, REGION_GRID - 1)
        region = (row * REGION_GRID + col).astype(np.int8)
        raw["position_region"] = np.where(move, region, raw["position_region"]).astype(np.int8)
        for key, period in (("slide_deg", 360.0), ("axis_deg", 180.0)):
            old = raw[key].astype(np.float64)
            new = np.mod(old + deg, period)
            new = np.where(new >= period, 0.0, new)
            ok = raw[key.replace("_deg", "_valid")].astype(bool)
            raw[key] = np.where(turned & ok, new, old).astype(np.float32)
        return angle

    def _captions(self, raw: dict[str, np.ndarray], idx: np.ndarray, para: np.ndarray) -> list[str]:
        cfg = self.config
        texts = []
        for i, index in enumerate(idx.tolist()):
            record = {k: raw[k][i] for k in language.REQUIRED_KEYS}
            if cfg.paraphrases:
                pool_seed = int(cfg.seed) * 1_000_003 + int(index)
                texts.append(language.describe_sample(
                    record, cfg.caption_style, self.image_size, paraphrase=int(para[i]), seed=pool_seed
                ))
            else:
                texts.append(language.describe(record, cfg.caption_style, self.image_size))
        return texts

    def _host_batch(self, idx: np.ndarray, epoch: int) -> dict[str, np.ndarray]:
        """The host half of a batch (reads, randomness, labels, captions, tokens: numpy and Python,
        what worker processes do); the stored markers and image ride along for ``_finish_batch``."""
        cfg = self.config
        raw = self._read(idx)
        para, angle, keep = self._sample_randomness(idx, epoch)
        angle = self._rotate_labels(raw, angle)
        tgt, valid = target_rules.targets_from_labels(raw, self.image_size)
        batch: dict[str, np.ndarray] = {"targets": tgt, "target_valid": valid}
        if cfg.captions:
            texts = self._captions(raw, idx, para)
            tokens = self.tokenizer.encode_batch(texts, max_length=cfg.max_text_length)
            batch.update(
                input_ids=np.asarray(tokens["input_ids"], np.int32),
                attention_mask=np.asarray(tokens["attention_mask"], np.int32),
                caption_id=np.array([caption_hash(t) for t in texts], np.int64),
            )
        for key in _LABEL_FIELDS:
            batch[key] = np.ascontiguousarray(raw[key])
        batch["index"] = idx.astype(np.int64)
        batch["rotation_deg"] = np.rad2deg(angle).astype(np.float32)
        batch.update(_markers=raw["markers"], _keep=keep, _angle=angle.astype(np.float32), _image=raw["image"])
        return batch

    def _finish_batch(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The array half: rotate, drop and unify the marker clouds, rotate the images. JAX on the
        default device, in the process that trains: on an accelerator this is a few milliseconds a
        batch, where on CPU cores it was most of a batch's cost (the cloud's k-nearest search: 365
        ms for 256 samples on the 2-core CPU, against 52 ms for the captions)."""
        cfg, aug = self.config, self.config.augment
        batch = dict(batch)
        markers, keep, angle, image_u8 = (batch.pop(k) for k in ("_markers", "_keep", "_angle", "_image"))
        points = _points_fn(bool(cfg.displacement_channels))(self.rest, markers, keep, angle, self._anchors, self._box_lo, self._box_hi)
        if aug.rotates and aug.rotate_image and np.any(angle != 0.0):
            image = np.asarray(_image_fn(self.image_size, self.face)(image_u8, angle))
        else:
            image = image_u8.astype(np.float32) * np.float32(1.0 / 255.0)
        return {"points": np.asarray(points, np.float32), "image": image, **batch}

    def _build_batch(self, idx: np.ndarray, epoch: int) -> dict[str, np.ndarray]:
        return self._finish_batch(self._host_batch(idx, epoch))

    def captions(self, indices, epoch: int = 0) -> list[str]:
        """The caption texts of global sample ``indices`` as ``epoch`` would give them (for inspection)."""
        idx = np.asarray(indices, np.int64).reshape(-1)
        raw = self._read(idx)
        para, angle, _ = self._sample_randomness(idx, epoch)
        self._rotate_labels(raw, angle)
        return self._captions(raw, idx, para)


__all__ = ["AugmentConfig", "LoaderConfig", "PrefetchIterator", "TactileLoader", "caption_hash", "SPLITS"]


# ------------------------------------------------------------------------------------- worker processes
_WORKER_LOADER: TactileLoader | None = None


def _init_worker(root: str, config: LoaderConfig, tokenizer) -> None:
    from fgcltp_jax.data.host_worker import init_host_worker

    init_host_worker()
    global _WORKER_LOADER
    _WORKER_LOADER = TactileLoader(root, config, tokenizer=tokenizer)


def _host_batch_in_worker(idx: np.ndarray, epoch: int) -> dict[str, np.ndarray]:
    return _WORKER_LOADER._host_batch(idx, epoch)
