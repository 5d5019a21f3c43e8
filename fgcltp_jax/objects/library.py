"""The procedural object library: 136 tagged meshes a 26 mm fingertip can touch, built in seconds.

Every object is a watertight, outward-wound triangle mesh in mm, centred at its bounding-box centre,
with a ``Texture`` that is embossed only where the surface is sampled (``objects.surface``), so the
meshes stay light. Long edges are bisected down to ``MAX_EDGE`` so that a ball query around the
contact selects a tight set of faces (a 40 mm box face would otherwise spread the samples over 40 mm).

Curved surfaces use enough segments that their chordal sagitta is < 0.02 mm at these sizes
(128 sections around cylinders, 4-5 icosphere subdivisions), below the texture amplitudes.
Axisymmetric parts (bolts, pins, cans, ...) have their axis along z, which is where the helical
``threaded`` / ``knurled`` textures wind.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Callable

import numpy as np
import shapely.affinity
import shapely.geometry as sg
import shapely.ops
import trimesh

from fgcltp_jax.objects.vocab import CATEGORIES, SHAPE_CLASSES
from fgcltp_jax.objects.textures import SMOOTH, Texture

N_OBJECTS = 136
MAX_EDGE = 2.5          # mm, longest edge after refinement of procedural meshes
SECTIONS = 128          # segments around a full circle
_QUAD = SECTIONS // 4   # shapely quad_segs for a SECTIONS-gon


# --------------------------------------------------------------------------- the object


@dataclasses.dataclass(frozen=True, eq=False)
class TactileObject:
    """A tagged mesh plus its per-face data (computed once, read-only)."""

    name: str
    category: str
    shape_class: str
    texture: Texture
    vertices: np.ndarray        # (V, 3) float64 mm, object frame
    faces: np.ndarray           # (F, 3) int64
    consistent_normals: bool    # faces consistently wound outward
    face_normals: np.ndarray    # (F, 3) unit
    face_areas: np.ndarray      # (F,) mm²
    face_centroids: np.ndarray  # (F, 3) mm
    face_max_edge: np.ndarray   # (F,) mm, longest edge of each face (its reach beyond the centroid)

    def __post_init__(self):
        if self.category not in CATEGORIES:
            raise ValueError(f"{self.name}: unknown category {self.category!r}; known: {', '.join(CATEGORIES)}")
        if self.shape_class not in SHAPE_CLASSES:
            raise ValueError(f"{self.name}: unknown shape class {self.shape_class!r}; known: {', '.join(SHAPE_CLASSES)}")

    @property
    def texture_class(self) -> str:
        return self.texture.kind

    @property
    def extents(self) -> np.ndarray:
        return self.vertices.max(axis=0) - self.vertices.min(axis=0)

    def to_trimesh(self) -> trimesh.Trimesh:
        return trimesh.Trimesh(self.vertices.copy(), self.faces.copy(), process=False)

    @classmethod
    def from_arrays(cls, vertices, faces, *, name, category, shape_class, texture, consistent_normals) -> "TactileObject":
        """Centre at the bounding-box centre and derive the per-face arrays (degenerate faces dropped)."""
        v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
        f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
        if len(v) == 0 or len(f) == 0:
            raise ValueError(f"{name}: empty mesh")
        if not np.isfinite(v).all():
            raise ValueError(f"{name}: non-finite vertices")
        if f.min() < 0 or f.max() >= len(v):
            raise ValueError(f"{name}: face indices out of range")
        v = v - 0.5 * (v.min(axis=0) + v.max(axis=0))
        tri = v[f]
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        norm = np.linalg.norm(cross, axis=1)
        keep = norm > 1e-12
        if not keep.any():
            raise ValueError(f"{name}: all faces are degenerate")
        f, tri, cross, norm = f[keep], tri[keep], cross[keep], norm[keep]
        edges = np.stack([np.linalg.norm(tri[:, (i + 1) % 3] - tri[:, i], axis=1) for i in range(3)], axis=1)
        arrays = dict(
            vertices=v, faces=f, face_normals=cross / norm[:, None], face_areas=0.5 * norm,
            face_centroids=tri.mean(axis=1), face_max_edge=edges.max(axis=1),
        )
        for a in arrays.values():
            a.setflags(write=False)  # shared through the lru_cache: nobody may mutate them
        return cls(name=name, category=category, shape_class=shape_class, texture=texture,
                   consistent_normals=bool(consistent_normals), **arrays)

    @classmethod
    def from_mesh(cls, mesh: trimesh.Trimesh, *, name, category, shape_class, texture,
                  consistent_normals: bool | None = None) -> "TactileObject":
        if consistent_normals is None:
            consistent_normals = bool(mesh.is_winding_consistent and mesh.is_watertight)
        return cls.from_arrays(mesh.vertices, mesh.faces, name=name, category=category, shape_class=shape_class,
                               texture=texture, consistent_normals=consistent_normals)


# --------------------------------------------------------------------------- geometry helpers


def _finish(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Merge, orient outward, and bisect edges longer than MAX_EDGE (crack-free, stays watertight)."""
    mesh = trimesh.Trimesh(mesh.vertices, mesh.faces, process=True)
    if not mesh.is_winding_consistent:
        mesh.fix_normals()
    if mesh.volume < 0:
        mesh.invert()
    v, f = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, MAX_EDGE, max_iter=16)
    return trimesh.Trimesh(v, f, process=False)


def _union(*meshes):
    return trimesh.boolean.union(list(meshes), engine="manifold")


def _difference(a, *cutters):
    return trimesh.boolean.difference([a, *cutters], engine="manifold")


def _move(mesh, xyz):
    return mesh.copy().apply_translation(xyz)


def _rot(mesh, angle, axis):
    return mesh.copy().apply_transform(trimesh.transformations.rotation_matrix(angle, axis))


def _extrude(poly, height: float):
    """Extrude a shapely polygon along z, centred on z = 0."""
    m = trimesh.creation.extrude_polygon(poly, height, engine="manifold")
    return _move(m, (0.0, 0.0, -0.5 * height))


def _circle(r, center=(0.0, 0.0)):
    return sg.Point(*center).buffer(r, quad_segs=_QUAD)


def _ngon(n, circumradius, phase=np.pi / 2):
    a = phase + np.arange(n) * 2 * np.pi / n
    return sg.Polygon(np.c_[circumradius * np.cos(a), circumradius * np.sin(a)])


def _hexagon(across_flats):
    return _ngon(6, across_flats / np.sqrt(3.0), phase=0.0)


def _star(n, r_out, r_in):
    a = np.pi / 2 + np.arange(2 * n) * np.pi / n
    r = np.where(np.arange(2 * n) % 2 == 0, r_out, r_in)
    return sg.Polygon(np.c_[r * np.cos(a), r * np.sin(a)])


def _cross(span, width):
    return shapely.ops.unary_union([sg.box(-span / 2, -width / 2, span / 2, width / 2),
                                    sg.box(-width / 2, -span / 2, width / 2, span / 2)])


def _stadium(length, width):
    return sg.LineString([(-(length - width) / 2, 0.0), ((length - width) / 2, 0.0)]).buffer(
        width / 2, quad_segs=_QUAD)


def _gear_profile(module, teeth, bore):
    """Trapezoid-tooth spur gear: addendum m, dedendum 1.25 m, tooth ~half the circular pitch."""
    rp = module * teeth / 2
    ra, rf = rp + module, rp - 1.25 * module
    pitch = 2 * np.pi / teeth
    pts = []
    for i in range(teeth):
        a = i * pitch
        for r, da in ((rf, -0.30), (ra, -0.13), (ra, 0.13), (rf, 0.30)):
            pts.append((r * np.cos(a + da * pitch), r * np.sin(a + da * pitch)))
    return sg.Polygon(pts).difference(_circle(bore))


def _densify(profile, step=0.8 * MAX_EDGE):
    """Insert points so no segment of an (r, z) polyline is longer than ``step``."""
    p = np.asarray(profile, dtype=float)
    out = [p[:1]]
    for a, b in zip(p[:-1], p[1:]):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        out.append(a + (b - a) * (np.arange(1, n + 1) / n)[:, None])
    return np.concatenate(out)


def _cylinder(r, h):
    """A revolved cylinder: its caps are rings of quads, not fans (fans explode under bisection)."""
    return _revolve([(0, -h / 2), (r, -h / 2), (r, h / 2), (0, h / 2)])


def _cone(r, h):
    return _revolve([(0, -h / 2), (r, -h / 2), (0, h / 2)])


def _sphere(r):
    return trimesh.creation.icosphere(subdivisions=4 if r <= 20 else 5, radius=r)


def _ellipsoid(a, b, c):
    m = trimesh.creation.icosphere(subdivisions=4 if max(a, b, c) <= 20 else 5, radius=1.0)
    m.apply_scale((a, b, c))
    return m


def _rounded_box(x, y, z, r):
    """Convex hull of eight corner spheres: a box with edges and corners rounded to ``r``."""
    s = trimesh.creation.icosphere(subdivisions=4, radius=r).vertices
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
    corners *= 0.5 * np.array([x, y, z]) - r
    return trimesh.convex.convex_hull((corners[:, None, :] + s[None]).reshape(-1, 3))


def _revolve(profile_rz):
    """Revolve an (r, z) polyline from axis to axis about z (closed, watertight)."""
    return trimesh.creation.revolve(_densify(profile_rz), sections=SECTIONS)


def _arc(r0, z0, r1, z1, n=24):
    """Quarter-ellipse from (r0, z0) (tangent horizontal) to (r1, z1) (tangent vertical)."""
    phi = np.linspace(0.0, np.pi / 2, n)
    return np.c_[r0 + (r1 - r0) * np.sin(phi), z0 + (z1 - z0) * (1.0 - np.cos(phi))]


# --------------------------------------------------------------------------- builders per family


def _u_cylinder(r, length):
    half = sg.Polygon(np.c_[r * np.cos(np.linspace(np.pi, 2 * np.pi, SECTIONS // 2 + 1)),
                            r * np.sin(np.linspace(np.pi, 2 * np.pi, SECTIONS // 2 + 1))])
    return _rot(_extrude(half, length), np.pi / 2, (1, 0, 0))  # curved face down, axis along y


def _groove_block(w, h, length, gw, gd):
    poly = sg.box(-w / 2, -h / 2, w / 2, h / 2).difference(sg.box(-gw / 2, h / 2 - gd, gw / 2, h / 2 + 1))
    return _rot(_extrude(poly, length), np.pi / 2, (1, 0, 0))  # groove on top, running along y


def _hex_bolt(d, s, k, length):
    head = _move(_extrude(_hexagon(s), k), (0, 0, k / 2))
    shank = _move(_cylinder(d / 2, length + 0.5), (0, 0, -(length + 0.5) / 2 + 0.5))
    return _union(head, shank)


def _cheese_screw(d, length):
    dk, k = 1.6 * d + 0.5, 0.65 * d
    head = _move(_cylinder(dk / 2, k), (0, 0, k / 2))
    shank = _move(_cylinder(d / 2, length + 0.5), (0, 0, -(length + 0.5) / 2 + 0.5))
    return _union(head, shank)


def _bearing_ring(D, d, B):
    """Outer ring of a deep-groove ball bearing: an annulus with a toroidal raceway in its bore."""
    t = (D - d) / 4.0
    r_in = D / 2 - t
    ring = _extrude(_circle(D / 2).difference(_circle(r_in)), B)
    groove = trimesh.creation.torus(r_in + 0.1 * t, min(0.45 * t, 0.35 * B), major_sections=SECTIONS,
                                    minor_sections=48)
    return _difference(ring, groove)


def _mug(r, h, wall):
    body = _cylinder(r, h)
    cavity = _move(_cylinder(r - wall, h), (0, 0, wall))
    handle = trimesh.creation.torus(0.32 * h, 0.09 * h, major_sections=96, minor_sections=48)
    handle = _move(_rot(handle, np.pi / 2, (1, 0, 0)), (r + 0.12 * h, 0, 0))
    return _difference(_union(body, handle), cavity)  # cut after the union: no handle inside the cup


def _bottle(r, h, neck_r, neck_h):
    shoulder = 0.62 * h
    body = [(0, 0)] + _arc(r - 2, 0, r, 2, 8).tolist()
    top = [(r, shoulder)] + [(neck_r + (r - neck_r) * np.cos(a), shoulder + (h - neck_h - shoulder) * np.sin(a))
                             for a in np.linspace(0, np.pi / 2, 24)[1:]]
    return _revolve(body + top + [(neck_r, h), (0, h)])


def _bowl(R, H, base, wall):
    outer = _arc(base, 0, R, H, 32)
    inner = _arc(base - wall, wall, R - wall, H, 32)[::-1]
    return _revolve([(0, 0), *outer.tolist(), *inner.tolist(), (0, wall)])


def _cup(r0, r1, h, wall):
    return _revolve([(0, 0), (r0, 0), (r1, h), (r1 - wall, h), (r0 - wall, wall), (0, wall)])


def _plate(R, h, rim):
    return _revolve([(0, 0), (R - rim, 0), (R, h), (R - 0.6 * rim, h), (R - rim, 0.35 * h), (0, 0.35 * h)])


def _egg(r, top, bottom):
    m = trimesh.creation.icosphere(subdivisions=5, radius=r)
    v = m.vertices.copy()
    v[:, 2] *= np.where(v[:, 2] > 0, top / r, bottom / r)
    return trimesh.Trimesh(v, m.faces, process=False)


def _pen(r, length, tip):
    body = _move(trimesh.creation.capsule(height=length, radius=r, count=[SECTIONS, 64]), (0, 0, 0))
    cone = _move(_cone(r * 0.7, tip), (0, 0, length / 2 + 0.5 * r + tip / 2))
    return _union(body, cone)


def _marker(r, length, cap_len):
    body = _cylinder(r, length)
    cap = _move(_cylinder(r + 0.6, cap_len), (0, 0, length / 2 - cap_len / 2 + 3))
    return _union(body, cap)


def _spoon(length, bowl_len, bowl_w):
    bowl = _ellipsoid(bowl_len / 2, bowl_w / 2, 0.22 * bowl_w)
    handle = _move(trimesh.creation.box((length - bowl_len * 0.8, 0.3 * bowl_w, 2.0)),
                   ((length - bowl_len * 0.8) / 2 + bowl_len * 0.3, 0, 0))
    return _union(bowl, handle)


# --------------------------------------------------------------------------- the catalogue


def T(kind, amplitude=0.0, wavelength=1.0, direction=(1.0, 0.0, 0.0), seed=0) -> Texture:
    return Texture(kind, amplitude, wavelength, direction, seed)


_Z = (0.0, 0.0, 1.0)

# ISO 4032 hex nuts: (M, across flats s, height m); ISO coarse pitch per M; ISO 7089 washers (d1, d2, h).
ISO_NUTS = {3: (5.5, 2.4), 4: (7.0, 3.2), 5: (8.0, 4.7), 6: (10.0, 5.2), 8: (13.0, 6.8), 10: (16.0, 8.4), 12: (18.0, 10.8)}
ISO_PITCH = {3: 0.5, 4: 0.7, 5: 0.8, 6: 1.0, 8: 1.25, 10: 1.5, 12: 1.75}
ISO_HEAD_K = {4: 2.8, 5: 3.5, 6: 4.0, 8: 5.3, 10: 6.4, 12: 7.5}
ISO_WASHERS = {3: (3.2, 7.0, 0.5), 4: (4.3, 9.0, 0.8), 5: (5.3, 10.0, 1.0), 6: (6.4, 12.0, 1.6),
               8: (8.4, 16.0, 1.6), 10: (10.5, 20.0, 2.0), 12: (13.0, 24.0, 2.5)}


def _thread(m):
    p = ISO_PITCH[m]
    return T("threaded", min(0.3, 0.3 * p), p, _Z)


def _specs() -> list[tuple[str, str, str, Texture, Callable[[], trimesh.Trimesh]]]:
    """(name, category, shape_class, texture, builder) for every object, in library order."""
    S: list = []

    def add(name, category, shape, texture, build):
        S.append((name, category, shape, texture, build))

    # primitives (32)
    for r, tex in ((2, SMOOTH), (4, SMOOTH), (6, T("rough", 0.08, 0.8, seed=11)),
                   (10, T("dotted", 0.12, 1.5)), (15, T("grooved", 0.15, 2.5, _Z))):
        add(f"sphere_r{r}", "primitive", "sphere", tex, functools.partial(_sphere, r))
    for r, h, tex in ((2, 20, SMOOTH), (4, 20, SMOOTH), (6, 30, T("knurled", 0.12, 1.0)),
                      (10, 30, T("ribbed", 0.15, 2.0, _Z)), (15, 40, T("grooved", 0.2, 3.0, _Z))):
        add(f"cylinder_r{r}_h{h}", "primitive", "cylinder", tex, functools.partial(_cylinder, r, h))
    for r, h, tex in ((2, 15, SMOOTH), (4, 20, SMOOTH), (6, 25, T("ribbed", 0.1, 1.5, _Z)), (8, 40, SMOOTH)):
        add(f"capsule_r{r}_h{h}", "primitive", "capsule", tex,
            functools.partial(trimesh.creation.capsule, height=h, radius=r, count=[SECTIONS, 64]))
    for x, y, z, tex in ((10, 10, 10, SMOOTH), (20, 10, 5, T("ribbed", 0.1, 1.2)),
                         (30, 20, 10, T("grooved", 0.15, 2.0, (0.0, 1.0, 0.0)))):
        add(f"box_{x}x{y}x{z}", "primitive", "box", tex, functools.partial(trimesh.creation.box, (x, y, z)))
    for x, y, z, r, tex in ((10, 10, 10, 1.0, SMOOTH), (20, 20, 8, 2.0, SMOOTH), (40, 30, 15, 3.0, T("dotted", 0.15, 2.5))):
        add(f"rounded_box_{x}x{y}x{z}", "primitive", "box", tex, functools.partial(_rounded_box, x, y, z, r))
    for r, h, tex in ((4, 8, SMOOTH), (6, 12, SMOOTH), (10, 15, T("rough", 0.1, 1.2, seed=12)),
                      (15, 20, T("dotted", 0.1, 2.0))):
        add(f"cone_r{r}_h{h}", "primitive", "cone", tex,
            functools.partial(_cone, r, h))
    for R, r, tex in ((6, 2, SMOOTH), (10, 3, SMOOTH), (15, 4, SMOOTH), (20, 6, T("rough", 0.15, 1.5, seed=13))):
        add(f"torus_R{R}_r{r}", "primitive", "torus", tex,
            functools.partial(trimesh.creation.torus, R, r, major_sections=SECTIONS, minor_sections=64))
    for a, b, c, tex in ((6, 4, 3, SMOOTH), (10, 6, 4, SMOOTH), (15, 10, 6, SMOOTH), (20, 12, 8, T("dotted", 0.2, 2.5))):
        add(f"ellipsoid_{a}x{b}x{c}", "primitive", "ellipsoid", tex, functools.partial(_ellipsoid, a, b, c))

    # TacFlex-style indenters, 10 mm tall (26)
    H = 10.0
    for i, span in enumerate((8, 12, 16)):
        add(f"cross_{span}", "indenter", "cross", SMOOTH, functools.partial(lambda s: _extrude(_cross(s, s / 4), H), span))
    for i, r in enumerate((4, 6, 8)):
        tex = T("rough", 0.1, 1.0, seed=14) if r == 8 else SMOOTH
        add(f"star_{2 * r}", "indenter", "star", tex, functools.partial(lambda r: _extrude(_star(5, r, 0.45 * r), H), r))
    for r in (3, 5, 7):
        tex = T("ribbed", 0.1, 1.0, (0.0, 1.0, 0.0)) if r == 7 else SMOOTH
        add(f"hexagon_{2 * r}", "indenter", "hexagon", tex, functools.partial(lambda r: _extrude(_ngon(6, r, 0.0), H), r))
    for r in (4, 6, 8):
        tex = T("dotted", 0.1, 1.2) if r == 8 else SMOOTH
        add(f"triangle_{2 * r}", "indenter", "triangle", tex, functools.partial(lambda r: _extrude(_ngon(3, r), H), r))
    for s in (6, 10, 14):
        tex = T("grooved", 0.1, 1.5) if s == 14 else SMOOTH
        add(f"square_{s}", "indenter", "square", tex,
            functools.partial(lambda s: _extrude(sg.box(-s / 2, -s / 2, s / 2, s / 2), H), s))
    for r in (3, 5, 7):
        add(f"u_cylinder_r{r}", "indenter", "u_cylinder", SMOOTH, functools.partial(_u_cylinder, r, H))
    for w, gw, gd in ((8, 2, 2), (12, 3, 2.5), (16, 4, 3)):
        add(f"groove_block_{w}", "indenter", "groove", SMOOTH, functools.partial(_groove_block, w, H * 0.8, H, gw, gd))
    for ro, ri in ((4, 2.5), (6, 4), (8, 5.5)):
        add(f"ring_{2 * ro}", "indenter", "ring", SMOOTH,
            functools.partial(lambda ro, ri: _extrude(_circle(ro).difference(_circle(ri)), H / 2), ro, ri))
    for s, d in ((12, 6), (16, 8)):
        add(f"nut_indenter_{s}", "indenter", "nut", SMOOTH,
            functools.partial(lambda s, d: _extrude(_hexagon(s).difference(_circle(d / 2)), H), s, d))

    # McMaster-like industrial parts (49)
    for m, (s, h) in ISO_NUTS.items():
        add(f"hex_nut_M{m}", "industrial", "nut", SMOOTH,
            functools.partial(lambda s, h, m: _extrude(_hexagon(s).difference(_circle(m / 2)), h), s, h, m))
    for m in (4, 6, 8, 10, 12):
        add(f"hex_bolt_M{m}x{3 * m + 10}", "industrial", "bolt", _thread(m),
            functools.partial(_hex_bolt, m, ISO_NUTS[m][0], ISO_HEAD_K[m], 3 * m + 10))
    for m in (3, 4, 5, 6):
        add(f"cheese_screw_M{m}x{4 * m + 4}", "industrial", "bolt", _thread(m), functools.partial(_cheese_screw, m, 4 * m + 4))
    for m, (d1, d2, h) in ISO_WASHERS.items():
        add(f"washer_M{m}", "industrial", "washer", SMOOTH,
            functools.partial(lambda d1, d2, h: _extrude(_circle(d2 / 2).difference(_circle(d1 / 2)), h), d1, d2, h))
    for mod, z, b in ((1.0, 12, 6), (1.0, 20, 6), (1.0, 30, 8), (1.5, 14, 8), (1.5, 24, 10), (2.0, 18, 12)):
        add(f"spur_gear_m{mod:g}_z{z}", "industrial", "gear", SMOOTH,
            functools.partial(lambda mod, z, b: _extrude(_gear_profile(mod, z, max(1.5, mod * z / 8)), b), mod, z, b))
    peg_len = 25.0
    pegs = {
        "round": (_circle(5), T("knurled", 0.1, 1.2)),
        "square": (sg.box(-4.5, -4.5, 4.5, 4.5), T("grooved", 0.12, 2.0, _Z)),
        "hexagonal": (_hexagon(9), SMOOTH),
        "triangular": (_ngon(3, 6), SMOOTH),
        "d_shaped": (_circle(5).difference(sg.box(3.5, -6, 6, 6)), SMOOTH),
        "keyed": (_circle(5).difference(sg.box(-1, 3.5, 1, 6)), SMOOTH),
    }
    for kind, (poly, tex) in pegs.items():
        add(f"peg_{kind}", "industrial", "peg", tex, functools.partial(_extrude, poly, peg_len))
    for d, L, lam in ((3, 20, 0.6), (4, 20, 0.8), (5, 25, 0.8), (6, 30, 1.0), (8, 35, 1.2), (10, 40, 1.5)):
        add(f"knurled_pin_d{d}x{L}", "industrial", "pin", T("knurled", min(0.2, 0.15 * lam + 0.03), lam),
            functools.partial(_cylinder, d / 2, L))
    for b, h, L, tex in ((4, 4, 20, SMOOTH), (5, 5, 25, SMOOTH), (6, 6, 30, SMOOTH), (8, 7, 40, T("grooved", 0.1, 1.5))):
        add(f"parallel_key_{b}x{h}x{L}", "industrial", "key", tex, functools.partial(lambda b, h, L: _extrude(_stadium(L, b), h), b, h, L))
    for code, (D, d, B), tex in (("608", (22, 8, 7), SMOOTH), ("6000", (26, 10, 8), SMOOTH),
                                  ("6201", (32, 12, 10), SMOOTH), ("6204", (47, 20, 14), T("grooved", 0.08, 1.0, _Z))):
        add(f"bearing_ring_{code}", "industrial", "bearing", tex, functools.partial(_bearing_ring, D, d, B))

    # household-like shapes (29)
    hh = "household"
    add("mug_small", hh, hh, T("grooved", 0.2, 3.0, _Z), functools.partial(_mug, 20, 45, 3))
    add("mug_espresso", hh, hh, SMOOTH, functools.partial(_mug, 16, 30, 2.5))
    add("bottle_water", hh, hh, T("ribbed", 0.25, 3.0, _Z), functools.partial(_bottle, 22, 80, 8, 12))
    add("bottle_small", hh, hh, SMOOTH, functools.partial(_bottle, 15, 60, 6, 10))
    add("bottle_vial", hh, hh, SMOOTH, functools.partial(_bottle, 8, 40, 4, 6))
    add("bowl_cereal", hh, hh, T("rough", 0.05, 2.0, seed=15), functools.partial(_bowl, 40, 35, 25, 3))
    add("bowl_small", hh, hh, SMOOTH, functools.partial(_bowl, 25, 22, 15, 2.5))
    add("can_soda", hh, hh, T("ribbed", 0.2, 2.5, _Z), functools.partial(_cylinder, 33, 80))
    add("can_food", hh, hh, T("ribbed", 0.3, 3.0, _Z), functools.partial(_cylinder, 37, 70))
    add("can_small", hh, hh, T("ribbed", 0.15, 2.0, _Z), functools.partial(_cylinder, 26, 50))
    add("cup_paper", hh, hh, T("ribbed", 0.1, 1.5, _Z), functools.partial(_cup, 25, 35, 70, 1.5))
    add("cup_shot", hh, hh, SMOOTH, functools.partial(_cup, 16, 21, 45, 2.5))
    add("egg_chicken", hh, hh, T("rough", 0.05, 1.0, seed=16), functools.partial(_egg, 21, 34, 25))
    add("egg_quail", hh, hh, SMOOTH, functools.partial(_egg, 13, 20, 15))
    add("pen_ballpoint", hh, hh, SMOOTH, functools.partial(_pen, 4.5, 70, 10))
    add("pen_thick", hh, hh, SMOOTH, functools.partial(_pen, 6.0, 60, 12))
    add("marker_grip", hh, hh, T("knurled", 0.15, 1.5), functools.partial(_marker, 7.5, 75, 30))
    add("marker_slim", hh, hh, SMOOTH, functools.partial(_marker, 5.0, 70, 25))
    add("spoon_tea", hh, hh, SMOOTH, functools.partial(_spoon, 70, 25, 16))
    add("spoon_table", hh, hh, SMOOTH, functools.partial(_spoon, 80, 35, 22))
    add("plate_dessert", hh, hh, T("grooved", 0.1, 2.0, (0.0, 1.0, 0.0)), functools.partial(_plate, 40, 6, 10))
    add("plate_saucer", hh, hh, SMOOTH, functools.partial(_plate, 30, 5, 7))
    add("dice_16", hh, hh, T("dotted", 0.25, 3.0), functools.partial(_rounded_box, 16, 16, 16, 1.5))
    add("dice_12", hh, hh, T("dotted", 0.2, 2.5), functools.partial(_rounded_box, 12, 12, 12, 1.2))
    add("dice_20", hh, hh, T("dotted", 0.3, 3.0), functools.partial(_rounded_box, 20, 20, 20, 2.0))
    add("ball_dotted", hh, hh, T("dotted", 0.2, 2.0), functools.partial(_sphere, 20))
    add("ball_rough", hh, hh, T("rough", 0.2, 2.0, seed=17), functools.partial(_sphere, 25))
    add("sponge_block", hh, hh, T("rough", 0.3, 2.5, seed=18), functools.partial(trimesh.creation.box, (60, 40, 20)))
    add("sponge_small", hh, hh, T("rough", 0.25, 1.5, seed=19), functools.partial(trimesh.creation.box, (40, 25, 15)))
    return S


def build_library_uncached() -> tuple[TactileObject, ...]:
    """Build all objects from scratch (deterministic; ``build_library`` caches this)."""
    out = []
    for name, category, shape, texture, build in _specs():
        mesh = _finish(build())
        out.append(TactileObject.from_mesh(mesh, name=name, category=category, shape_class=shape, texture=texture,
                                           consistent_normals=bool(mesh.is_winding_consistent)))
    if len(out) != N_OBJECTS:
        raise AssertionError(f"library has {len(out)} objects, expected {N_OBJECTS}")
    return tuple(out)


@functools.lru_cache(maxsize=1)
def build_library() -> tuple[TactileObject, ...]:
    return build_library_uncached()


@functools.lru_cache(maxsize=1)
def _by_name() -> dict[str, TactileObject]:
    return {o.name: o for o in build_library()}


def object_names() -> tuple[str, ...]:
    return tuple(o.name for o in build_library())


def get_object(name: str) -> TactileObject:
    try:
        return _by_name()[name]
    except KeyError:
        raise KeyError(f"unknown object {name!r}; known: {', '.join(object_names())}") from None
