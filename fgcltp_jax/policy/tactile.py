"""The policies' frozen touch: a pretrained FG-CLTP point tower applied to the pads' markers.

One function of arrays serves training and rollouts: :class:`TouchEncoder` maps each pad's markers
(..., N, 3) mm (passed through float16, as the demo files store them) to the unified cloud on the
profile's rest lattice (``data.augment.cloud_kernel``: no rotation, no dropout; the displacement
channels the encoder's run trained with) and then to the pooled ``FGCLTP.encode`` feature. It is a
pytree, so a jitted rollout takes the encoder's weights as an argument rather than as constants.
:class:`TouchCache` keeps the features of a demo folder on disk, one file per (encoder run, folder).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from fgcltp_jax.data.augment import Lattice, cloud_kernel
from fgcltp_jax.io_utils import atomic_path
from fgcltp_jax.models.fgcltp import FGCLTP, ModelConfig
from fgcltp_jax.sensor.profiles import get_profile

NUM_PADS = 2
CACHE_BATCH = 512
"""Clouds per encoder call when a demo folder's features are cached."""


def rest_lattice(profile: str = "dmtac") -> np.ndarray:
    """(N, 3) rest marker positions (mm) of the pads' sensor profile."""
    return np.asarray(get_profile(profile).marker_rest(), np.float32)


@struct.dataclass
class TouchEncoder:
    """``encoder(markers (..., N, 3)) -> (..., F)`` float32: the frozen pooled FG-CLTP feature of each cloud."""

    params: dict
    rest: jax.Array  # (N, 3) the profile's rest lattice, mm
    anchors: jax.Array
    box_lo: jax.Array
    box_hi: jax.Array
    model: ModelConfig = struct.field(pytree_node=False)

    @classmethod
    def load(cls, workdir: str | Path, profile: str = "dmtac") -> "TouchEncoder":
        """The point tower of the pretraining run in ``workdir`` at its latest checkpoint."""
        from fgcltp_jax.train.runs import restore

        _, params, config = restore(workdir)
        if "tactile" not in config.model.modalities:
            raise ValueError(f"{workdir} is a {config.model.variant!r} run: it has no point tower to encode markers")
        return cls.from_params(params, config.model, profile)

    @classmethod
    def from_params(cls, params: dict, model: ModelConfig, profile: str = "dmtac") -> "TouchEncoder":
        lattice = Lattice.from_rest(rest_lattice(profile))
        return cls(params=params, rest=jnp.asarray(lattice.rest), anchors=jnp.asarray(lattice.anchors),
                   box_lo=jnp.asarray(lattice.box_lo), box_hi=jnp.asarray(lattice.box_hi), model=model)

    @property
    def num_markers(self) -> int:
        return self.rest.shape[0]

    @property
    def dim(self) -> int:
        """The feature width F (2 x the point tower's width)."""
        c = 6 if self.model.displacement_channels else 3
        out = jax.eval_shape(lambda p: self.encode_points(p, jnp.zeros((1, 529, c))), self.params)
        return int(out.shape[-1])

    def encode_points(self, params: dict, points: jax.Array) -> jax.Array:
        return FGCLTP(self.model).apply({"params": params}, {"points": points}, method=FGCLTP.encode)

    def clouds(self, markers: jax.Array) -> jax.Array:
        """Markers (B, N, 3) mm -> unified clouds (B, 529, C), as the demo files would give them."""
        m = jnp.asarray(markers).astype(jnp.float16).astype(jnp.float32)
        kernel = cloud_kernel(bool(self.model.displacement_channels))
        b = m.shape[0]
        return kernel(self.rest, m, jnp.ones(m.shape[:2], bool), jnp.zeros(b), self.anchors, self.box_lo, self.box_hi)

    def __call__(self, markers: jax.Array) -> jax.Array:
        n = self.num_markers
        if markers.shape[-2:] != (n, 3):
            raise ValueError(f"markers must be (..., {n}, 3) for this encoder's lattice, got {markers.shape}")
        lead = markers.shape[:-2]
        flat = jnp.reshape(markers, (-1, n, 3))
        return self.encode_points(self.params, self.clouds(flat)).reshape(*lead, -1)


@jax.jit
def _encode(encoder: TouchEncoder, markers: jax.Array) -> jax.Array:
    return encoder(markers)


def touch_features(encoder: TouchEncoder | str | Path, markers: np.ndarray, batch: int = CACHE_BATCH, profile: str = "dmtac") -> np.ndarray:
    """Frozen features (..., 2, F) float32 of pad markers (..., 2, N, 3) mm, e.g. (E, T, 2, F), in
    batches of ``batch`` clouds; ``encoder`` is a :class:`TouchEncoder` or a pretraining run's folder."""
    if not isinstance(encoder, TouchEncoder):
        encoder = TouchEncoder.load(encoder, profile)
    n = encoder.num_markers
    if markers.shape[-2:] != (n, 3) or markers.shape[-3] != NUM_PADS:
        raise ValueError(f"markers must be (..., {NUM_PADS}, {n}, 3) for profile {profile!r}, got {markers.shape}")
    flat = np.asarray(markers).reshape(-1, n, 3)
    out = []
    for i in range(0, flat.shape[0], batch):
        part = np.asarray(flat[i:i + batch], np.float32)
        # A short last batch is padded, so that one compile serves every batch.
        padded = np.concatenate([part, np.repeat(part[-1:], batch - len(part), 0)]) if len(part) < batch else part
        out.append(np.asarray(_encode(encoder, padded))[: len(part)])
    features = np.concatenate(out).reshape(*markers.shape[:-2], -1)
    if not np.isfinite(features).all():
        raise ValueError("the touch encoder gave non-finite features")
    return features


def encoder_stamp(encoder_workdir: str | Path) -> dict:
    """``{"step", "config"}`` of a pretraining run's latest checkpoint: what a cache is keyed by."""
    from fgcltp_jax.train.runs import latest_record

    step, record = latest_record(encoder_workdir)
    return {"step": int(step), "config": record["config"]}


class TouchCache:
    """Touch features on disk, one ``.npy`` per (encoder run at its latest step, demo folder)."""

    def __init__(self, directory: str | Path, batch: int = CACHE_BATCH):
        self.directory = Path(directory)
        self.batch = batch  # pad clouds per encoder call

    def path(self, encoder_workdir: str | Path, demos) -> Path:
        encoder = Path(encoder_workdir).resolve()
        key = {"encoder": str(encoder), **encoder_stamp(encoder), "demos": str(demos.root.resolve()), "manifest": demos.manifest}
        digest = hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:16]
        return self.directory / f"{demos.task}-{digest}.npy"

    def get(self, encoder_workdir: str | Path, demos) -> np.ndarray:
        """(E, T, 2, F) float32 of a ``data.TaskDemos``: read from the cache, else computed and written atomically."""
        if demos.markers is None:
            raise ValueError(f"the demonstrations of {demos.task!r} were merged without their markers: compute touch "
                             "features per task, before merge_demos(..., markers=False)")
        path = self.path(encoder_workdir, demos)
        if path.exists():
            features = np.load(path)
            if features.shape[:3] != demos.markers.shape[:3]:
                raise ValueError(f"{path} holds {features.shape}, the demos need {demos.markers.shape[:3]} + (F,)")
            return features
        profile = demos.manifest.get("profile", "dmtac")
        features = touch_features(TouchEncoder.load(encoder_workdir, profile), demos.markers, batch=self.batch, profile=profile)
        with atomic_path(path) as tmp:
            np.save(tmp, features)
        return features


__all__ = ["NUM_PADS", "CACHE_BATCH", "rest_lattice", "TouchEncoder", "touch_features", "encoder_stamp", "TouchCache"]
