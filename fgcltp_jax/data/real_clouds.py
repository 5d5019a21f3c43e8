"""Real marker clouds from other sensors: N x 3 arrays in mm (any N), read and put on the unified grid.

Formats read by :func:`load_cloud` / :func:`load_frame`:

============== =========================================================================================
file           content
============== =========================================================================================
``.npy``       one (N, 3) float array, mm
``.txt/.csv``  N rows of 3 numbers, whitespace or comma separated (``#`` comments and blank lines skipped)
Tac3D block    text with blocks under ``---name---`` headers (``3D_Positions``, ``3D_Displacements``,
               ``3D_Forces``, ``3D_ResultantForce``, ``3D_ResultantMoment``), as written by the Tac3D SDK
               (such as ``rest_frame_HDL1.txt`` of the Tac3D sensor); detected by its headers, any suffix
============== =========================================================================================

* ``load_cloud(path)`` -> (N, 3): the cloud (for a Tac3D file, its current ``3D_Positions``).
* ``load_tac3d(path)`` -> dict of every block, e.g. ``{"3D_Positions": (400, 3), ...}``.
* ``load_frame(path, rest=None)`` -> (rest, deformed), each (N, 3): for a Tac3D file the rest is
  ``3D_Positions - 3D_Displacements`` (its reference frame) and the deformed cloud ``3D_Positions``;
  for a plain cloud ``rest`` (a file or an array) must be given, else the cloud is read as a rest frame.
* ``to_unified(rest, deformed)`` -> (529, 3) unified cloud (``sensor.unified.unify``);
  ``unify_frame`` -> the same with the count of markers lost and of those dropped as impossible.

Dome-shaped sensors. Tac3D's gel is a dome: at rest its markers sit at z = 7.7-11.1 mm. The unified
cloud's z is the indentation relative to the *rest surface*, so ``to_unified`` subtracts each marker's
rest z from both clouds (rest -> (x, y, 0), deformed z -> z - z_rest) before unifying: a rest frame
gives exactly zero indentation, and a press gives negative z as on the simulated flat sensors (z out
of the gel). The in-plane layout (x, y) is normalised to [-1, 1] by ``unify`` itself.

Errors: ValueError, naming the file, for an unreadable or unparsable file, a wrong shape (not (N, 3),
or fewer than 4 markers), or a cloud with no finite marker. Rows with NaN are kept (lost markers).

Impossible markers. A marker lives in a gel layer bonded to a rigid backing, so a deformed marker
farther than the gel's reach outside the rest layout's box in x or y, or farther than it from its rest
height, is a tracking or unit error, not a touch: ``unify_frame`` treats it as lost, like a NaN
marker, and counts it (``to_unified`` warns). The reach (``gel_reach``) is the sensor profile's gel
thickness, or without a profile the rest layout's larger extent (lenient: the gel is not known).
"""

from __future__ import annotations

import dataclasses
import os
import re
import warnings
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from fgcltp_jax.sensor.profiles import SensorProfile
from fgcltp_jax.sensor.unified import UNIFIED_POINTS, unify

_HEADER = re.compile(r"^-{2,}\s*([A-Za-z0-9_]+)\s*-{2,}\s*$")
MIN_MARKERS = 4


def _check(cloud: np.ndarray, where: str) -> np.ndarray:
    cloud = np.asarray(cloud)
    if cloud.dtype.kind not in "fiu":
        raise ValueError(f"{where}: marker cloud must be numeric, got dtype {cloud.dtype}")
    cloud = cloud.astype(np.float64)
    if cloud.ndim != 2 or cloud.shape[1] != 3:
        raise ValueError(f"{where}: marker cloud must be (N, 3) mm, got shape {cloud.shape}")
    if cloud.shape[0] < MIN_MARKERS:
        raise ValueError(f"{where}: marker cloud has {cloud.shape[0]} markers, at least {MIN_MARKERS} are needed")
    finite = np.all(np.isfinite(cloud), axis=1)
    if not finite.any():
        raise ValueError(f"{where}: marker cloud has no finite marker (all NaN / inf)")
    return cloud


def _read_text(path: Path) -> str:
    try:
        return path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: cannot read marker cloud ({type(e).__name__}: {e})") from None


def _parse_rows(lines, where: str) -> np.ndarray:
    rows = []
    for n, line in lines:
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = [p for p in re.split(r"[,\s;]+", line) if p]
        try:
            rows.append([float(p) for p in parts])
        except ValueError:
            raise ValueError(f"{where}: line {n}: not numbers: {line[:60]!r}") from None
        if len(rows[-1]) != 3:
            raise ValueError(f"{where}: line {n}: expected 3 columns (x, y, z mm), got {len(rows[-1])}")
    if not rows:
        raise ValueError(f"{where}: no marker rows")
    return np.asarray(rows, np.float64)


def _is_tac3d(text: str) -> bool:
    return any(_HEADER.match(line.strip()) for line in text.splitlines()[:50])


def _parse_tac3d(text: str, path: Path) -> dict[str, np.ndarray]:
    blocks: dict[str, list] = {}
    name = None
    for n, line in enumerate(text.splitlines(), 1):
        m = _HEADER.match(line.strip())
        if m:
            name = m.group(1)
            blocks[name] = []
        elif name is not None:
            blocks[name].append((n, line))
    out = {}
    for name, lines in blocks.items():
        if any(line.strip() for _, line in lines):
            out[name] = _parse_rows(lines, f"{path} [{name}]")
    if "3D_Positions" not in out:
        raise ValueError(f"{path}: Tac3D file without a 3D_Positions block (blocks: {sorted(out)})")
    return out


def load_tac3d(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Every block of a Tac3D text frame by name (each (rows, 3)); positions/displacements checked."""
    path = Path(path)
    text = _read_text(path)
    if not _is_tac3d(text):
        raise ValueError(f"{path}: not a Tac3D block file (no ---name--- headers)")
    blocks = _parse_tac3d(text, path)
    blocks["3D_Positions"] = _check(blocks["3D_Positions"], f"{path} [3D_Positions]")
    if "3D_Displacements" in blocks and blocks["3D_Displacements"].shape != blocks["3D_Positions"].shape:
        raise ValueError(f"{path}: 3D_Displacements {blocks['3D_Displacements'].shape} does not match 3D_Positions {blocks['3D_Positions'].shape}")
    return blocks


def load_cloud(path: str | os.PathLike) -> np.ndarray:
    """(N, 3) float64 marker cloud in mm from ``.npy``, ``.txt`` / ``.csv`` or a Tac3D block file."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such marker-cloud file")
    if path.suffix.lower() == ".npy":
        try:
            cloud = np.load(path, allow_pickle=False)
        except Exception as e:  # noqa: BLE001 - any numpy failure is an unreadable file
            raise ValueError(f"{path}: cannot read .npy marker cloud ({type(e).__name__}: {e})") from None
        return _check(cloud, str(path))
    text = _read_text(path)
    if _is_tac3d(text):
        return load_tac3d(path)["3D_Positions"]
    return _check(_parse_rows(enumerate(text.splitlines(), 1), str(path)), str(path))


def load_frame(path: str | os.PathLike, rest: str | os.PathLike | np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(rest, deformed) (N, 3) mm of one frame (module notes)."""
    path = Path(path)
    if rest is None and path.is_file() and path.suffix.lower() != ".npy" and _is_tac3d(_read_text(path)):
        blocks = load_tac3d(path)
        pos = blocks["3D_Positions"]
        disp = blocks.get("3D_Displacements", np.zeros_like(pos))
        return pos - disp, pos
    deformed = load_cloud(path)
    if rest is None:
        return deformed.copy(), deformed
    rest_arr = load_cloud(rest) if isinstance(rest, (str, os.PathLike)) else _check(rest, "rest cloud")
    if rest_arr.shape != deformed.shape:
        raise ValueError(f"{path}: deformed cloud {deformed.shape} and rest cloud {rest_arr.shape} differ in shape")
    return rest_arr, deformed


@dataclasses.dataclass(frozen=True)
class UnifiedFrame:
    points: np.ndarray  # (529, 3), or (529, 6) with displacement channels
    lost: int  # markers treated as lost: NaN, not in ``valid``, or impossible
    impossible: int  # of those, markers beyond the gel's reach (module notes)


def gel_reach(rest: np.ndarray, profile: SensorProfile | None = None) -> float:
    """mm a deformed marker may lie outside its rest layout's box, or from its rest height (module notes)."""
    if profile is not None:
        return float(profile.thickness)
    finite = rest[np.all(np.isfinite(rest), axis=1)]
    return float((finite[:, :2].max(axis=0) - finite[:, :2].min(axis=0)).max())


def impossible_markers(rest: np.ndarray, deformed: np.ndarray, reach: float) -> np.ndarray:
    """(N,) bool: finite deformed markers beyond ``reach`` of the gel (module notes)."""
    finite = np.all(np.isfinite(rest), axis=1)
    lo, hi = rest[finite, :2].min(axis=0) - reach, rest[finite, :2].max(axis=0) + reach
    with np.errstate(invalid="ignore"):
        off_face = np.any((deformed[:, :2] < lo) | (deformed[:, :2] > hi), axis=1)
        off_height = np.abs(deformed[:, 2] - rest[:, 2]) > reach
    return (off_face | off_height) & np.all(np.isfinite(deformed), axis=1)


def unify_frame(rest: np.ndarray, deformed: np.ndarray, valid: np.ndarray | None = None, displacement_channels: bool = False,
                profile: SensorProfile | None = None) -> UnifiedFrame:
    """The unified cloud of one frame, each marker's rest z subtracted first (dome-shaped sensors),
    impossible markers treated as lost (module notes); ``profile``: the sensor's, if known."""
    rest = _check(rest, "rest cloud")
    deformed = _check(deformed, "deformed cloud")
    if rest.shape != deformed.shape:
        raise ValueError(f"rest {rest.shape} and deformed {deformed.shape} clouds differ in shape")
    impossible = impossible_markers(rest, deformed, gel_reach(rest, profile))
    deformed = np.where(impossible[:, None], np.nan, deformed)
    ok = np.all(np.isfinite(deformed), axis=1) & np.all(np.isfinite(rest), axis=1)
    if valid is not None:
        ok &= np.asarray(valid, bool)
    if not ok.any():
        raise ValueError(f"no marker left to unify ({int(impossible.sum())} of {len(rest)} beyond the gel's reach)")
    z0 = rest[:, 2:3]
    flat_rest = np.concatenate([rest[:, :2], np.zeros_like(z0)], axis=1)
    flat_deformed = np.concatenate([deformed[:, :2], deformed[:, 2:3] - z0], axis=1)
    cloud = unify(jnp.asarray(flat_rest, jnp.float32), jnp.asarray(flat_deformed, jnp.float32),
                  None if valid is None else jnp.asarray(valid, bool))
    points = np.asarray(cloud.points)
    assert points.shape == (UNIFIED_POINTS, 3)
    if displacement_channels:
        from fgcltp_jax.sensor.unified import DISPLACEMENT_UNIT_MM

        points = np.concatenate([points, np.asarray(cloud.displacement) / DISPLACEMENT_UNIT_MM], axis=-1)
    return UnifiedFrame(points=points, lost=int((~ok).sum()), impossible=int(impossible.sum()))


def to_unified(rest: np.ndarray, deformed: np.ndarray, valid: np.ndarray | None = None, displacement_channels: bool = False,
               profile: SensorProfile | None = None) -> np.ndarray:
    """The unified cloud (529, 3) (or (529, 6) with displacement channels, as the loader builds them)
    of one frame (``unify_frame``); warns when markers were dropped as impossible."""
    frame = unify_frame(rest, deformed, valid, displacement_channels, profile)
    if frame.impossible:
        warnings.warn(f"{frame.impossible} marker(s) beyond the gel's reach treated as lost ({frame.lost} lost in all)", stacklevel=2)
    return frame.points
