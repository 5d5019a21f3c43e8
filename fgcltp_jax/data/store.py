"""A sharded, memory-mappable, verifiable dataset store.

Layout of a dataset folder::

    root/manifest.json                      # what the folder holds; rewritten atomically per shard
    root/shards/shard_00000/<field>.npy     # plain ``np.save`` files, so ``np.load(mmap_mode="r")`` maps them

Why this shape: generating tactile data is slow and gets killed, so every shard is written into a
temporary folder and renamed into place only when complete, and the manifest (with a sha256 and byte
size per file) is the single source of truth for which shards are finished. A second
``write_dataset`` call resumes after the finished shards; the caller guarantees shard ``i`` depends
only on ``i``, so a resumed dataset equals an uninterrupted one byte for byte. Nothing in the
manifest depends on time or machine, so the same generator gives the same bytes.

Reading checks what can be checked: ``open_dataset`` refuses data of another generator version than
this code's (``check_generator_version``), and ``Dataset.verify(cached=True)``, which the training
loader calls, hashes each file once and remembers it in ``ROOT/.verified.json`` (a cache, not part of
the dataset; deleting it only costs a re-hash).

Command line: ``python -m fgcltp_jax.data.store verify ROOT [--allow-version-mismatch]``.
"""

from __future__ import annotations

import argparse
import bisect
import collections
import dataclasses
import hashlib
import json
import operator
import os
import re
import shutil
import sys
import tempfile
import warnings
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from fgcltp_jax.data.version import GENERATOR_VERSION
from fgcltp_jax.io_utils import atomic_path

SCHEMA_VERSION = 1

MANIFEST_NAME = "manifest.json"
SHARDS_DIR = "shards"
_TMP_PREFIX = ".tmp-"
_FIELD_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.\-]*$")
_HASH_CHUNK = 1 << 20
_SHARD_CACHE = 16  # memory maps kept open; bounded so thousands of shards don't exhaust file handles
STAMP_NAME = ".verified.json"
ALLOW_VERSION_MISMATCH_ENV = "FGCLTP_ALLOW_VERSION_MISMATCH"
# Files this process found intact: absolute path -> the stat identity and sha256 it was checked at.
_VERIFIED: dict[str, dict[str, Any]] = {}


class DatasetError(ValueError):
    """A problem with a dataset's files on disk (the message names the file)."""


@dataclasses.dataclass(frozen=True)
class FieldSpec:
    """One array per sample: ``shape`` excludes the leading sample axis."""

    name: str
    shape: tuple[int, ...]
    dtype: str

    def __post_init__(self):
        if not isinstance(self.name, str) or not _FIELD_NAME.match(self.name):
            raise ValueError(f"field name {self.name!r} must be a plain file name (letters, digits, _ . -)")
        try:
            shape = tuple(int(d) for d in self.shape)
        except TypeError:
            raise ValueError(f"field {self.name!r}: shape {self.shape!r} is not a tuple of ints") from None
        if any(d < 0 for d in shape):
            raise ValueError(f"field {self.name!r}: shape {shape} has a negative dimension")
        try:
            dtype = np.dtype(self.dtype)
        except TypeError:
            raise ValueError(f"field {self.name!r}: {self.dtype!r} is not a numpy dtype") from None
        # Only plain, native-order dtypes: the name must round-trip exactly, or the manifest would lie.
        if dtype.hasobject or dtype.fields is not None or np.dtype(dtype.name) != dtype:
            raise ValueError(f"field {self.name!r}: dtype {self.dtype!r} is not a plain native numpy dtype")
        object.__setattr__(self, "shape", shape)
        object.__setattr__(self, "dtype", dtype.name)

    def to_json(self) -> dict[str, Any]:
        return {"name": self.name, "shape": list(self.shape), "dtype": self.dtype}

    @classmethod
    def from_json(cls, obj: Any) -> FieldSpec:
        return cls(name=obj["name"], shape=tuple(obj["shape"]), dtype=obj["dtype"])


# ----------------------------------------------------------------------------------------------- helpers


def _shard_dirname(index: int) -> str:
    return f"shard_{index:05d}"


def _dumps(obj: Any) -> str:
    """The one JSON form of the manifest (sorted keys, fixed indent), so equal content gives equal bytes."""
    return json.dumps(obj, sort_keys=True, indent=2, allow_nan=False) + "\n"


def normalize_json(metadata: Any) -> Any:
    """What ``metadata`` becomes after a trip through the manifest (tuples -> lists, int keys -> str)."""
    try:
        return json.loads(json.dumps(metadata, sort_keys=True, allow_nan=False))
    except (TypeError, ValueError) as e:
        raise ValueError(f"metadata is not JSON-able: {e}") from None


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(_HASH_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def _file_identity(path: Path) -> dict[str, Any]:
    """What a stamp trusts a checked file by. Any write changes mtime or ctime, and a copy (even one that
    keeps mtime) has a new inode and ctime, so a stamp never vouches for bytes it did not hash."""
    st = path.stat()
    return {"bytes": st.st_size, "mtime_ns": st.st_mtime_ns, "ctime_ns": st.st_ctime_ns, "inode": st.st_ino}


def _file_problem(path: Path, want: dict[str, Any]) -> str | None:
    """What is wrong with ``path`` against its manifest entry, or None: the one check of a file's bytes
    (``Dataset.verify``, stamped or not)."""
    if not path.is_file():
        return f"{path}: file missing"
    size = path.stat().st_size
    if size != int(want["bytes"]):
        return f"{path}: {size} bytes, manifest says {want['bytes']}"
    if _sha256_file(path) != want["sha256"]:
        return f"{path}: sha256 differs from the manifest (corrupt)"
    return None


def _read_stamp(root: Path) -> dict[str, Any]:
    """The folder's record of files found intact; unreadable counts as empty (it only saves hashing)."""
    try:
        files = json.loads((root / STAMP_NAME).read_text(encoding="utf-8")).get("files", {})
    except (OSError, UnicodeDecodeError, ValueError, AttributeError):
        return {}
    return files if isinstance(files, dict) else {}


def _write_stamp(root: Path, files: dict[str, Any]) -> None:
    try:
        with atomic_path(root / STAMP_NAME) as tmp:
            tmp.write_text(_dumps({"files": files}), encoding="utf-8")
    except OSError:  # a read-only dataset folder: this process still remembers what it checked
        pass


def _read_npy_header(path: Path) -> tuple[tuple[int, ...], bool, np.dtype]:
    """(shape, fortran_order, dtype) from a .npy header, without reading the data."""
    with open(path, "rb") as f:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            return np.lib.format.read_array_header_1_0(f)
        if version == (2, 0):
            return np.lib.format.read_array_header_2_0(f)
        raise ValueError(f"unsupported .npy format version {version}")


def _write_manifest(path: Path, manifest: dict[str, Any]) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(_dumps(manifest))
            f.flush()
            os.fsync(f.fileno())


def _fsync_dir(path: Path) -> None:
    """Make a rename durable; silently skipped where directories can't be opened (Windows)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _load_manifest(root: Path) -> dict[str, Any]:
    path = root / MANIFEST_NAME
    if not path.is_file():
        raise DatasetError(f"{path}: no manifest (not a dataset folder, or its writer never started)")
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DatasetError(f"{path}: manifest is not readable JSON ({e})") from None
    if not isinstance(manifest, dict):
        raise DatasetError(f"{path}: manifest is not a JSON object")
    version = manifest.get("schema_version")
    if version != SCHEMA_VERSION:
        raise DatasetError(
            f"{path}: manifest has schema_version {version!r}, but this code reads schema_version {SCHEMA_VERSION}"
        )
    return manifest


def _validate_shard(index: int, arrays: Any, fields: Sequence[FieldSpec]) -> dict[str, np.ndarray]:
    """Check make_shard's output against the field specs; errors name the shard and the field."""
    if not isinstance(arrays, dict):
        raise ValueError(f"make_shard({index}) returned {type(arrays).__name__}, expected a dict of arrays")
    names = [f.name for f in fields]
    missing = [n for n in names if n not in arrays]
    extra = sorted(str(k) for k in arrays if k not in names)
    if missing or extra:
        raise ValueError(f"make_shard({index}): missing fields {missing}, unexpected fields {extra}")
    out: dict[str, np.ndarray] = {}
    length = None
    for spec in fields:
        arr = np.asarray(arrays[spec.name])
        if arr.dtype != np.dtype(spec.dtype):
            raise ValueError(f"make_shard({index}): field {spec.name!r} has dtype {arr.dtype}, expected {spec.dtype}")
        if arr.ndim != 1 + len(spec.shape) or tuple(arr.shape[1:]) != spec.shape:
            raise ValueError(
                f"make_shard({index}): field {spec.name!r} has shape {arr.shape}, expected (n, *{spec.shape})"
            )
        if length is None:
            length = arr.shape[0]
        elif arr.shape[0] != length:
            raise ValueError(
                f"make_shard({index}): field {spec.name!r} has {arr.shape[0]} samples, "
                f"but {fields[0].name!r} has {length}"
            )
        out[spec.name] = np.ascontiguousarray(arr)
    if not length:
        raise ValueError(f"make_shard({index}) returned an empty shard (every shard needs at least 1 sample)")
    return out


def _write_shard(shards_dir: Path, index: int, arrays: dict[str, np.ndarray]) -> dict[str, Any]:
    """Write a shard into a temporary folder, then rename it into place; returns its manifest entry."""
    tmp = Path(tempfile.mkdtemp(dir=shards_dir, prefix=f"{_TMP_PREFIX}{_shard_dirname(index)}-"))
    try:
        files = {}
        for name, arr in arrays.items():
            path = tmp / f"{name}.npy"
            with open(path, "wb") as f:
                np.save(f, arr, allow_pickle=False)
                f.flush()
                os.fsync(f.fileno())
            files[name] = {"sha256": _sha256_file(path), "bytes": path.stat().st_size}
        final = shards_dir / _shard_dirname(index)
        if final.exists():  # written by a run killed before its manifest update: recomputed, replaced
            shutil.rmtree(final)
        os.rename(tmp, final)
        _fsync_dir(shards_dir)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    n = next(iter(arrays.values())).shape[0]
    return {"index": index, "num_samples": int(n), "files": files}


def _clean_leftovers(root: Path, finished: set[int]) -> None:
    """Remove what a killed run leaves behind: temp folders/files and shard folders the manifest lacks."""
    for tmp in root.glob(f".{MANIFEST_NAME}.*"):
        tmp.unlink(missing_ok=True)
    shards_dir = root / SHARDS_DIR
    if not shards_dir.is_dir():
        return
    for entry in shards_dir.iterdir():
        if entry.name.startswith(_TMP_PREFIX):
            shutil.rmtree(entry, ignore_errors=True)
        elif entry.name.startswith("shard_") and entry.is_dir():
            try:
                index = int(entry.name[len("shard_"):])
            except ValueError:
                continue
            if index not in finished:
                shutil.rmtree(entry)


# ------------------------------------------------------------------------------------------------ writer


class DatasetWriter:
    """A dataset folder opened for writing: its manifest checked (or started) and its finished shards
    known, so that shards can be written one at a time, in any order, beside another writer's
    (``generate.generate`` writes a dataset and its real-proxy twin from one simulation).
    ``write_dataset`` is the loop over one writer.

    A folder whose manifest describes a different dataset (metadata, fields or shard count) raises
    DatasetError instead of mixing two datasets."""

    def __init__(self, root: str | os.PathLike, *, fields: Sequence[FieldSpec], num_shards: int, metadata: dict):
        root = Path(root)
        fields = tuple(fields)
        if not fields:
            raise ValueError("write_dataset needs at least one field")
        if not all(isinstance(f, FieldSpec) for f in fields):
            raise ValueError("fields must be FieldSpec instances")
        names = [f.name for f in fields]
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate field names in {names}")
        if isinstance(num_shards, bool) or not isinstance(num_shards, int) or num_shards < 1:
            raise ValueError(f"num_shards must be a positive int, got {num_shards!r}")
        if not isinstance(metadata, dict):
            raise ValueError(f"metadata must be a dict, got {type(metadata).__name__}")
        metadata = normalize_json(metadata)
        fields_json = [f.to_json() for f in fields]
        self.root, self.fields, self.num_shards = root, fields, num_shards
        self._manifest_path = root / MANIFEST_NAME

        if self._manifest_path.exists():
            existing = _load_manifest(root)
            diffs = []
            if existing.get("metadata") != metadata:
                old = existing.get("metadata") if isinstance(existing.get("metadata"), dict) else {}
                keys = sorted(k for k in set(old) | set(metadata) if old.get(k) != metadata.get(k))
                diffs.append(f"metadata (keys differing: {', '.join(keys) or '?'})")
            if existing.get("fields") != fields_json:
                diffs.append(f"fields (folder: {existing.get('fields')}, call: {fields_json})")
            if existing.get("num_shards") != num_shards:
                diffs.append(f"num_shards (folder: {existing.get('num_shards')}, call: {num_shards})")
            if diffs:
                raise DatasetError(
                    f"{self._manifest_path}: this folder holds a different dataset; differs in " + "; ".join(diffs)
                    + ". Use a new folder (or delete this one) instead of mixing datasets."
                )
            # Opening checks that every finished shard is still intact before building on it.
            Dataset(root)
            shards = list(existing["shards"])
        else:
            if root.exists() and any(root.iterdir()):
                raise DatasetError(f"{root}: folder is not empty and has no {MANIFEST_NAME}; refusing to write into it")
            shards = []

        self._manifest = {
            "schema_version": SCHEMA_VERSION,
            "metadata": metadata,
            "fields": fields_json,
            "num_shards": num_shards,
            "shards": shards,
            "num_samples": sum(s["num_samples"] for s in shards),
        }
        self.done = {s["index"] for s in shards}
        if not self.complete:
            _clean_leftovers(root, self.done)
            # Written before any shard so that the folder commits to this dataset from the first moment.
            _write_manifest(self._manifest_path, self._manifest)
            (root / SHARDS_DIR).mkdir(parents=True, exist_ok=True)

    @property
    def complete(self) -> bool:
        return len(self.done) == self.num_shards

    def missing(self) -> list[int]:
        """The shards not yet written, in order."""
        return [i for i in range(self.num_shards) if i not in self.done]

    def write(self, index: int, made) -> None:
        """Write shard ``index`` from ``made``: its arrays, or ``(arrays, info)`` with a JSON-able dict of
        counts about how the shard was made (kept in its manifest entry, summed by ``Dataset.info_totals``)."""
        if not 0 <= index < self.num_shards:
            raise ValueError(f"shard index {index} is outside 0..{self.num_shards - 1}")
        if index in self.done:
            raise ValueError(f"{self.root}: shard {index} is already written")
        arrays, info = made if isinstance(made, tuple) else (made, None)
        if info is not None and not isinstance(info, dict):
            raise ValueError(f"make_shard({index}): info must be a dict, got {type(info).__name__}")
        arrays = _validate_shard(index, arrays, self.fields)
        entry = _write_shard(self.root / SHARDS_DIR, index, arrays)
        if info:
            entry["info"] = normalize_json(info)
        shards = self._manifest["shards"]
        shards.append(entry)
        shards.sort(key=lambda s: s["index"])
        self.done.add(index)
        self._manifest["num_samples"] = sum(s["num_samples"] for s in shards)
        _write_manifest(self._manifest_path, self._manifest)

    def dataset(self) -> Dataset:
        return Dataset(self.root)


def write_dataset(
    root: str | os.PathLike,
    *,
    fields: Sequence[FieldSpec],
    num_shards: int,
    make_shard: Callable[[int], dict[str, np.ndarray]],
    metadata: dict,
    progress: Callable[[int, int], None] | None = None,
) -> Dataset:
    """Write (or resume writing) a dataset of ``num_shards`` shards; returns it opened.

    ``make_shard(i)`` must depend only on ``i``: resuming skips the shards the manifest lists as
    finished and recomputes the rest. It returns the shard's arrays, or ``(arrays, info)`` with a
    JSON-able dict of counts about how the shard was made (kept in its manifest entry, summed by
    ``Dataset.info_totals``). A folder whose manifest describes a different dataset
    (metadata, fields or shard count) raises DatasetError instead of mixing two datasets.
    """
    writer = DatasetWriter(root, fields=fields, num_shards=num_shards, metadata=metadata)
    for index in writer.missing():
        writer.write(index, make_shard(index))
        if progress is not None:
            progress(len(writer.done), num_shards)
    return writer.dataset()


# ------------------------------------------------------------------------------------------------ reader


class Dataset:
    """A dataset folder opened for reading: shards are memory-mapped read-only on first use.

    Opening checks the manifest and (with ``check_sizes``) every file's byte size and .npy header,
    which is cheap and catches truncated or swapped files; ``verify()`` also hashes the contents.
    """

    def __init__(self, root: str | os.PathLike, *, check_sizes: bool = True):
        self.root = Path(root)
        manifest = _load_manifest(self.root)
        mpath = self.root / MANIFEST_NAME
        try:
            self.metadata: dict = manifest["metadata"]
            self.fields: tuple[FieldSpec, ...] = tuple(FieldSpec.from_json(f) for f in manifest["fields"])
            self.num_shards: int = int(manifest["num_shards"])
            self._shards: list[dict[str, Any]] = sorted(manifest["shards"], key=lambda s: s["index"])
            listed_total = int(manifest["num_samples"])
            counts = [int(s["num_samples"]) for s in self._shards]
            for s in self._shards:  # every field listed with a hash and a size
                for f in self.fields:
                    if not isinstance(s["files"][f.name]["sha256"], str):
                        raise TypeError(f"shard {s['index']} field {f.name!r}: sha256 is not a string")
                    int(s["files"][f.name]["bytes"])
        except (KeyError, TypeError, ValueError) as e:
            raise DatasetError(f"{mpath}: malformed manifest ({type(e).__name__}: {e})") from None
        indices = [s["index"] for s in self._shards]
        if len(set(indices)) != len(indices) or any(not 0 <= i < self.num_shards for i in indices):
            raise DatasetError(f"{mpath}: malformed manifest (shard indices {indices} for {self.num_shards} shards)")
        if sum(counts) != listed_total:
            raise DatasetError(f"{mpath}: num_samples {listed_total} but the shards sum to {sum(counts)}")
        self.num_samples: int = listed_total
        self.complete: bool = len(self._shards) == self.num_shards
        self._offsets = np.cumsum([0] + counts)  # global index of each shard's first sample
        self._specs = {f.name: f for f in self.fields}
        self._cache: collections.OrderedDict[int, dict[str, np.ndarray]] = collections.OrderedDict()
        if check_sizes:
            for pos in range(len(self._shards)):
                for spec in self.fields:
                    self._check_file(pos, spec)

    # -- internals

    def _path(self, pos: int, name: str) -> Path:
        return self.root / SHARDS_DIR / _shard_dirname(self._shards[pos]["index"]) / f"{name}.npy"

    def _check_file(self, pos: int, spec: FieldSpec) -> None:
        path = self._path(pos, spec.name)
        entry = self._shards[pos]
        if not path.is_file():
            raise DatasetError(f"{path}: file missing (listed in the manifest)")
        size, want = path.stat().st_size, int(entry["files"][spec.name]["bytes"])
        if size != want:
            raise DatasetError(f"{path}: {size} bytes, manifest says {want} (truncated or replaced)")
        try:
            shape, fortran, dtype = _read_npy_header(path)
        except (OSError, ValueError) as e:
            raise DatasetError(f"{path}: unreadable .npy header ({e})") from None
        expected = (int(entry["num_samples"]), *spec.shape)
        if tuple(shape) != expected or dtype != np.dtype(spec.dtype) or fortran:
            raise DatasetError(
                f"{path}: .npy header says shape {tuple(shape)} dtype {dtype}"
                f"{' (Fortran order)' if fortran else ''}, manifest says shape {expected} dtype {spec.dtype}"
            )

    def _load(self, pos: int) -> dict[str, np.ndarray]:
        if pos in self._cache:
            self._cache.move_to_end(pos)
            return self._cache[pos]
        out = {}
        n = int(self._shards[pos]["num_samples"])
        for spec in self.fields:
            path = self._path(pos, spec.name)
            try:
                arr = np.load(path, mmap_mode="r", allow_pickle=False)
            except (OSError, ValueError) as e:
                raise DatasetError(f"{path}: cannot map ({e})") from None
            if arr.shape != (n, *spec.shape) or arr.dtype != np.dtype(spec.dtype):
                raise DatasetError(
                    f"{path}: shape {arr.shape} dtype {arr.dtype}, manifest says {(n, *spec.shape)} {spec.dtype}"
                )
            out[spec.name] = arr
        self._cache[pos] = out
        if len(self._cache) > _SHARD_CACHE:
            self._cache.popitem(last=False)
        return out

    def _field_names(self, fields: Sequence[str] | None) -> list[str]:
        if fields is None:
            return [f.name for f in self.fields]
        names = [fields] if isinstance(fields, str) else list(fields)
        for n in names:
            if n not in self._specs:
                raise KeyError(f"unknown field {n!r}; known fields: {', '.join(self._specs)}")
        return names

    # -- public

    @property
    def num_finished_shards(self) -> int:
        return len(self._shards)

    def __len__(self) -> int:
        return self.num_samples

    @property
    def shard_info(self) -> list[dict]:
        """Per finished shard, the counts its generator reported (``write_dataset``); {} if none."""
        return [dict(s.get("info", {})) for s in self._shards]

    def info_totals(self) -> dict[str, float]:
        """Every numeric count of ``shard_info`` summed over the finished shards."""
        totals: dict[str, float] = {}
        for info in self.shard_info:
            for k, v in info.items():
                if isinstance(v, (int, float)) and not isinstance(v, bool):
                    totals[k] = totals.get(k, 0) + v
        return totals

    def __repr__(self) -> str:
        return (f"Dataset({str(self.root)!r}, samples={self.num_samples}, "
                f"shards={len(self._shards)}/{self.num_shards}, fields={[f.name for f in self.fields]})")

    def shard(self, i: int) -> dict[str, np.ndarray]:
        """Shard ``i`` (position among finished shards) as read-only memory maps."""
        i = int(i)
        n = len(self._shards)
        if not -n <= i < n:
            raise IndexError(f"shard {i} out of range for {n} finished shards")
        return dict(self._load(i % n))

    def field(self, name: str) -> np.ndarray:
        """One field of every sample, concatenated in memory (mind the size)."""
        (name,) = self._field_names([name])
        spec = self._specs[name]
        if not self._shards:
            return np.empty((0, *spec.shape), dtype=spec.dtype)
        return np.concatenate([self._load(p)[name] for p in range(len(self._shards))], axis=0)

    def __getitem__(self, index: int) -> dict[str, np.ndarray]:
        """One sample by global index (negative counts from the end); arrays are copies."""
        index = operator.index(index)
        if not -self.num_samples <= index < self.num_samples:
            raise IndexError(f"sample {index} out of range for {self.num_samples} samples")
        index %= self.num_samples
        pos = bisect.bisect_right(self._offsets.tolist(), index) - 1
        local = index - int(self._offsets[pos])
        return {name: np.array(arr[local]) for name, arr in self._load(pos).items()}

    def batches(
        self,
        batch_size: int,
        *,
        fields: Sequence[str] | None = None,
        shuffle: bool = False,
        seed: int = 0,
        drop_last: bool = False,
    ) -> Iterator[dict[str, np.ndarray]]:
        """Batches across shard boundaries; with ``shuffle`` a permutation fixed by ``seed``."""
        if isinstance(batch_size, bool) or not isinstance(batch_size, (int, np.integer)) or batch_size < 1:
            raise ValueError(f"batch_size must be a positive int, got {batch_size!r}")
        names = self._field_names(fields)
        n = self.num_samples
        order = np.random.default_rng(seed).permutation(n) if shuffle else np.arange(n)
        stop = n - n % batch_size if drop_last else n
        offsets = self._offsets
        for start in range(0, stop, batch_size):
            idx = order[start:min(start + batch_size, stop)]
            if not shuffle:
                yield self._contiguous(int(idx[0]), int(idx[-1]) + 1, names)
                continue
            pos = np.searchsorted(offsets, idx, side="right") - 1
            local = idx - offsets[pos]
            out = {nm: np.empty((len(idx), *self._specs[nm].shape), self._specs[nm].dtype) for nm in names}
            for p in np.unique(pos):
                mask = pos == p
                sel = local[mask]
                arrays = self._load(int(p))
                for nm in names:
                    out[nm][mask] = arrays[nm][sel]
            yield out

    def _contiguous(self, start: int, stop: int, names: list[str]) -> dict[str, np.ndarray]:
        first = int(np.searchsorted(self._offsets, start, side="right") - 1)
        last = int(np.searchsorted(self._offsets, stop - 1, side="right") - 1)
        parts: dict[str, list[np.ndarray]] = {nm: [] for nm in names}
        for p in range(first, last + 1):
            lo = max(start, int(self._offsets[p])) - int(self._offsets[p])
            hi = min(stop, int(self._offsets[p + 1])) - int(self._offsets[p])
            arrays = self._load(p)
            for nm in names:
                parts[nm].append(arrays[nm][lo:hi])
        return {nm: np.concatenate(v, axis=0) for nm, v in parts.items()}

    def verify(self, *, cached: bool = False) -> None:
        """Hash every listed file against the manifest; raise naming the first bad file and the count.

        With ``cached`` (the training loader's way) a file found intact before, by this process or by
        any earlier one (``ROOT/.verified.json``), is not hashed again while its size, mtime, ctime and
        inode are unchanged, and newly checked intact files are added to the stamp (kept in memory
        only where the folder is read-only). A stamp cannot see corruption that leaves a file's stat
        alone (bit rot on the disk): without ``cached`` (``data_tools.verify``) every byte is hashed.
        """
        bad: list[str] = []
        stamp = _read_stamp(self.root) if cached else {}
        trusted: dict[str, Any] = {}
        for pos, entry in enumerate(self._shards):
            for spec in self.fields:
                path = self._path(pos, spec.name)
                want = entry["files"][spec.name]
                if cached and path.is_file():
                    rel, key = str(path.relative_to(self.root)), str(path.absolute())
                    seen = {"sha256": want["sha256"], **_file_identity(path)}
                    if stamp.get(rel) == seen or _VERIFIED.get(key) == seen:
                        trusted[rel] = _VERIFIED[key] = seen
                        continue
                problem = _file_problem(path, want)
                if problem is not None:
                    bad.append(problem)
                elif cached:  # identity taken before hashing: a write during the hash changes it
                    trusted[rel] = _VERIFIED[key] = seen
        if cached and trusted != stamp:
            _write_stamp(self.root, trusted)
        if bad:
            more = f" ({len(bad)} bad files in all)" if len(bad) > 1 else " (1 bad file)"
            raise DatasetError(bad[0] + more)


def version_mismatch_allowed() -> bool:
    """Whether ``FGCLTP_ALLOW_VERSION_MISMATCH`` (any value but empty or 0) lets old data be read."""
    return os.environ.get(ALLOW_VERSION_MISMATCH_ENV, "") not in ("", "0")


def check_generator_version(dataset: Dataset, *, allow_version_mismatch: bool = False) -> None:
    """Refuse a dataset written by another ``data.generate.GENERATOR_VERSION`` than this code's: its
    samples follow rules this code no longer makes. ``allow_version_mismatch`` (or the environment
    variable ``FGCLTP_ALLOW_VERSION_MISMATCH=1``) reads it on purpose, with a warning. A folder without
    a ``generator_version`` was not written by ``data.generate`` (a plain store) and is not checked."""
    found = dataset.metadata.get("generator_version") if isinstance(dataset.metadata, dict) else None
    if found is None:
        return

    if found == GENERATOR_VERSION:
        return
    message = (f"{dataset.root / MANIFEST_NAME}: written by generator_version {found!r}, but this code generates "
               f"version {GENERATOR_VERSION}")
    if allow_version_mismatch or version_mismatch_allowed():
        warnings.warn(message + "; read anyway (version mismatch allowed)", stacklevel=2)
        return
    raise DatasetError(
        message + ". Regenerate it into a new folder, or read it on purpose with allow_version_mismatch=True, "
        f"{ALLOW_VERSION_MISMATCH_ENV}=1 or data_tools.verify --allow-version-mismatch"
    )


def open_dataset(root: str | os.PathLike, *, allow_version_mismatch: bool = False) -> Dataset:
    """Open a dataset folder to read it: ``Dataset(root)`` and ``check_generator_version``."""
    dataset = Dataset(root)
    check_generator_version(dataset, allow_version_mismatch=allow_version_mismatch)
    return dataset


# ------------------------------------------------------------------------------------------------ CLI


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m fgcltp_jax.data.store", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p_verify = sub.add_parser("verify", help="check every file of a dataset against its manifest")
    p_verify.add_argument("root")
    p_verify.add_argument("--allow-version-mismatch", action="store_true",
                          help="accept data of another generator version than this code's (warns)")
    args = parser.parse_args(argv)
    try:
        ds = Dataset(args.root)
        print(f"{ds.root}: {ds.num_samples} samples, {ds.num_finished_shards}/{ds.num_shards} shards"
              f"{'' if ds.complete else ' (incomplete)'}")
        check_generator_version(ds, allow_version_mismatch=args.allow_version_mismatch)
        for f in ds.fields:
            print(f"  {f.name}: shape {f.shape} dtype {f.dtype}")
        ds.verify()
    except DatasetError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print("ok")
    return 0


if __name__ == "__main__":
    sys.exit(main())
