"""Load any STL / OBJ / PLY mesh (or a folder of them) as a ``TactileObject``.

Units: ``"mm"``, ``"cm"``, ``"m"`` or ``"auto"``. Auto assumes metres when the largest bounding-box
extent is < 2.0 (YCB and most scan datasets ship metres; no touchable object is < 2 mm in a mm file
and > 2 m in a metre file) and scales by 1000; otherwise it assumes mm.

Scanned meshes are often open or badly wound, so watertightness is never required; such a mesh gets
``consistent_normals = False`` and the surface sampler (``objects.surface``) then keeps back faces too. The texture of a loaded
mesh is a tag only (amplitude 0): whatever relief it has is already in the geometry.

Tags come from an optional ``tags.json`` next to the meshes, ``{"file stem": {"shape": ...,
"texture": ..., "category": ...}}``, each key optional; defaults "irregular" / "unknown" / "loaded".
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import trimesh

from fgcltp_jax.objects.vocab import CATEGORIES, SHAPE_CLASSES, TEXTURE_CLASSES
from fgcltp_jax.objects.library import TactileObject
from fgcltp_jax.objects.textures import Texture

MESH_SUFFIXES = (".stl", ".obj", ".ply")
UNIT_SCALE = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
AUTO_METRES_BELOW = 2.0   # largest extent (file units) under which "auto" assumes metres
TAGS_FILE = "tags.json"


def _check_tag(path, what, value, vocabulary):
    if value not in vocabulary:
        raise ValueError(f"{path}: bad {what} tag {value!r}; known: {', '.join(vocabulary)}")
    return value


def _stl_damage(path: Path) -> str | None:
    """Why an STL file is cut short or corrupt, or None. A binary STL states its triangle count
    (50 bytes each after an 84-byte header) and an ASCII one closes every facet and itself, so a
    partial copy shows; trimesh would read it as an empty or smaller mesh without a word."""
    data = path.read_bytes()
    if len(data) >= 84:
        count = struct.unpack("<I", data[80:84])[0]
        if len(data) == 84 + 50 * count:
            return None
    if data.lstrip()[:5].lower() == b"solid":  # ASCII (a binary header may also start so: checked above)
        text = data.decode("ascii", errors="replace").lower()
        opened, closed = text.count("facet normal"), text.count("endfacet")
        ends = text.rstrip().split("\n")[-1].lstrip().startswith("endsolid")
        if opened != closed or not ends:
            return f"truncated or corrupt ASCII STL ({closed} of {opened} facets complete{'' if ends else ', no closing endsolid'})"
        return None
    if len(data) < 84:
        return f"truncated or corrupt STL ({len(data)} bytes, shorter than the 84-byte binary header)"
    return (f"truncated or corrupt binary STL: its header declares {count} triangles ({84 + 50 * count} bytes), "
            f"the file has {len(data)} bytes")


def load_mesh(path, *, units: str = "auto", shape_class: str | None = None, texture_class: str | None = None,
              name: str | None = None, category: str = "loaded") -> TactileObject:
    """One mesh file as a TactileObject in mm, centred at its bounding-box centre."""
    path = Path(path)
    if units not in UNIT_SCALE and units != "auto":
        raise ValueError(f"{path}: unknown units {units!r}; use one of mm, cm, m, auto")
    shape_class = _check_tag(path, "shape", shape_class or "irregular", SHAPE_CLASSES)
    texture_class = _check_tag(path, "texture", texture_class or "unknown", TEXTURE_CLASSES)
    category = _check_tag(path, "category", category, CATEGORIES)
    if path.suffix.lower() == ".stl" and path.is_file() and path.stat().st_size > 0:
        damage = _stl_damage(path)
        if damage:
            raise ValueError(f"{path}: {damage}")
    try:
        mesh = trimesh.load(str(path), force="mesh")
    except Exception as e:  # trimesh raises many types for garbage input
        raise ValueError(f"{path}: unreadable mesh, truncated or corrupt ({type(e).__name__}: {e})") from e
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.vertices) == 0 or len(mesh.faces) == 0:
        size = path.stat().st_size if path.is_file() else 0
        what = "empty file" if size == 0 else f"none could be read from its {size} bytes: truncated or corrupt?"
        raise ValueError(f"{path}: no triangles ({what})")
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    if not np.isfinite(vertices).all():
        raise ValueError(f"{path}: mesh has non-finite vertices")
    extent = float((vertices.max(axis=0) - vertices.min(axis=0)).max())
    if not extent > 0.0:
        raise ValueError(f"{path}: mesh has zero extent")
    scale = (1000.0 if extent < AUTO_METRES_BELOW else 1.0) if units == "auto" else UNIT_SCALE[units]
    consistent = bool(mesh.is_winding_consistent and mesh.is_watertight)
    if consistent and mesh.volume < 0:
        mesh.invert()
    try:
        return TactileObject.from_arrays(
            np.asarray(mesh.vertices, dtype=np.float64) * scale, mesh.faces, name=name or path.stem,
            category=category, shape_class=shape_class, texture=Texture(texture_class, 0.0),
            consistent_normals=consistent)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from e


def load_mesh_folder(folder, *, units: str = "auto") -> tuple[TactileObject, ...]:
    """Every STL / OBJ / PLY in ``folder`` (sorted by name; other files skipped), tagged by ``tags.json``."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ValueError(f"{folder}: not a folder")
    tags: dict = {}
    tags_path = folder / TAGS_FILE
    if tags_path.exists():
        try:
            tags = json.loads(tags_path.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"{tags_path}: invalid JSON ({e})") from e
        if not isinstance(tags, dict):
            raise ValueError(f"{tags_path}: expected an object keyed by file stem")
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in MESH_SUFFIXES)
    if not files:
        raise ValueError(f"{folder}: no mesh files ({', '.join(MESH_SUFFIXES)})")
    out = []
    for p in files:
        t = tags.get(p.stem, {})
        unknown = set(t) - {"shape", "texture", "category"}
        if unknown:
            raise ValueError(f"{p}: unknown tag keys {sorted(unknown)} in {TAGS_FILE}")
        out.append(load_mesh(p, units=units, shape_class=t.get("shape"), texture_class=t.get("texture"),
                             category=t.get("category", "loaded")))
    return tuple(out)
