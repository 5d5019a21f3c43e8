"""The object library, textures, surface sampling and mesh loader (fgcltp_jax.objects)."""

from __future__ import annotations

import collections
import json
from pathlib import Path

import jax
import numpy as np
import pytest
import trimesh

from fgcltp_jax.objects.vocab import CATEGORIES, SHAPE_CLASSES, TEXTURE_CLASSES
from fgcltp_jax.objects import library as L
from fgcltp_jax.objects.mesh_loader import load_mesh, load_mesh_folder
from fgcltp_jax.objects import surface
from fgcltp_jax.objects.surface import sample_surface
from fgcltp_jax.objects.textures import Texture, displacement, resolvable_by, texture_params

YCB = Path(__file__).resolve().parents[2] / "shared" / "meshes" / "ycb"
NON_SMOOTH = ("ribbed", "grooved", "knurled", "dotted", "threaded", "rough")


@pytest.fixture(scope="module")
def lib():
    return L.build_library()


# --------------------------------------------------------------------------- library


def test_library_size_names_and_tags(lib):
    assert len(lib) == L.N_OBJECTS == 136
    names = [o.name for o in lib]
    assert len(set(names)) == len(names)
    assert L.object_names() == tuple(names)
    for o in lib:
        assert o.category in CATEGORIES and o.category != "loaded"
        assert o.shape_class in SHAPE_CLASSES and o.shape_class != "irregular"
        assert o.texture_class in TEXTURE_CLASSES and o.texture_class != "unknown"
    shapes = {o.shape_class for o in lib}
    assert shapes == set(SHAPE_CLASSES) - {"irregular"}
    assert {o.category for o in lib} == set(CATEGORIES) - {"loaded"}
    textures = collections.Counter(o.texture_class for o in lib)
    for kind in NON_SMOOTH:
        assert textures[kind] >= 8, textures
    for o in lib:
        if o.texture_class != "smooth":
            assert 0.05 <= o.texture.amplitude <= 0.3, o.name
            assert 0.5 <= o.texture.wavelength <= 3.0, o.name


def test_get_object(lib):
    assert L.get_object("hex_nut_M6") is next(o for o in lib if o.name == "hex_nut_M6")
    with pytest.raises(KeyError, match="hex_nut_M6"):
        L.get_object("no_such_thing")


def test_iso_parts(lib):
    nut = L.get_object("hex_nut_M8")
    assert nut.extents[2] == pytest.approx(6.8)
    assert nut.extents[:2].min() == pytest.approx(13.0, abs=1e-6)  # across flats
    bolts = [o for o in lib if o.shape_class == "bolt"]
    assert {o.texture.wavelength for o in bolts} <= {0.5, 0.7, 0.8, 1.0, 1.25, 1.5, 1.75}
    assert all(o.texture_class == "threaded" for o in bolts)


def test_deterministic(lib):
    again = L.build_library_uncached()
    for a, b in zip(lib, again):
        assert a.name == b.name
        np.testing.assert_array_equal(a.vertices, b.vertices)
        np.testing.assert_array_equal(a.faces, b.faces)


def test_meshes_valid(lib):
    for o in lib:
        assert len(o.vertices) > 0 and len(o.faces) > 0, o.name
        assert np.isfinite(o.vertices).all(), o.name
        assert o.consistent_normals, o.name
        lo, hi = o.vertices.min(axis=0), o.vertices.max(axis=0)
        np.testing.assert_allclose(lo + hi, 0.0, atol=1e-9, err_msg=o.name)  # centred
        assert 3.0 <= (hi - lo).max() <= 100.0, o.name
        assert o.face_max_edge.max() <= L.MAX_EDGE + 1e-9, o.name
        np.testing.assert_allclose(np.linalg.norm(o.face_normals, axis=1), 1.0, atol=1e-5)
        m = o.to_trimesh()
        assert m.is_watertight and m.is_winding_consistent, o.name
        assert m.volume > 0, o.name  # outward winding


def test_arrays_read_only(lib):
    with pytest.raises(ValueError):
        lib[0].vertices[0, 0] = 1.0


# --------------------------------------------------------------------------- textures


def _plane(n=4000, seed=0):
    rng = np.random.default_rng(seed)
    p = np.c_[rng.uniform(-10, 10, (n, 2)), np.zeros(n)]
    return p, np.tile([0.0, 0.0, 1.0], (n, 1))


def test_smooth_is_zero():
    p, n = _plane()
    assert np.all(displacement(Texture("smooth"), p, n) == 0.0)
    assert np.all(displacement(Texture("ribbed", 0.0, 1.0), p, n) == 0.0)
    assert np.all(displacement(Texture("unknown"), p, n) == 0.0)


def test_ribbed_period():
    lam, amp = 1.7, 0.2
    d = np.array([np.cos(0.4), np.sin(0.4), 0.0])
    t = Texture("ribbed", amp, lam, tuple(d))
    p, n = _plane()
    h = displacement(t, p, n)
    np.testing.assert_allclose(displacement(t, p + lam * d, n), h, atol=1e-5)
    perp = np.array([-d[1], d[0], 0.0])
    np.testing.assert_allclose(displacement(t, p + 3.3 * perp, n), h, atol=1e-5)  # ribs run across d
    assert not np.allclose(displacement(t, p + 0.5 * lam * d, n), h)
    s = np.array([[0.0, 0, 0], 0.5 * lam * d])
    np.testing.assert_allclose(displacement(t, s, n[:2]), [amp, 0.0], atol=1e-6)
    assert h.min() >= 0 and h.max() <= amp + 1e-6


def test_grooved_cuts_narrow_grooves():
    t = Texture("grooved", 0.15, 2.0)
    p, n = _plane(20000)
    h = displacement(t, p, n)
    assert h.max() <= 0.0 and h.min() >= -0.15 - 1e-6
    assert 0.15 <= np.mean(h < 0) <= 0.3


def test_dotted_and_knurled_bounds():
    p, n = _plane(20000)
    for kind in ("dotted", "knurled"):
        h = displacement(Texture(kind, 0.2, 1.5), p, n)
        assert h.min() >= 0.0 and h.max() <= 0.2 + 1e-6 and h.max() > 0.1, kind
    # knurl on a cylinder: diamond pattern, periodic along z with the wavelength
    r, lam = 4.0, 1.0
    rng = np.random.default_rng(1)
    th, z = rng.uniform(-np.pi, np.pi, 3000), rng.uniform(-5, 5, 3000)
    p = np.c_[r * np.cos(th), r * np.sin(th), z]
    n = np.c_[np.cos(th), np.sin(th), np.zeros_like(th)]
    t = Texture("knurled", 0.1, lam)
    np.testing.assert_allclose(displacement(t, p + [0, 0, lam], n), displacement(t, p, n), atol=1e-5)


def test_threaded_is_helical():
    lam, r = 1.25, 4.0
    t = Texture("threaded", 0.2, lam, (0.0, 0.0, 1.0))
    rng = np.random.default_rng(2)
    th, z = rng.uniform(-np.pi, np.pi, 2000), rng.uniform(-10, 10, 2000)
    n = np.c_[np.cos(th), np.sin(th), np.zeros_like(th)]
    h = displacement(t, np.c_[r * np.cos(th), r * np.sin(th), z], n)
    for dth in (0.3, 1.7, -2.5):
        th2 = th + dth
        q = np.c_[r * np.cos(th2), r * np.sin(th2), z + lam * dth / (2 * np.pi)]
        np.testing.assert_allclose(displacement(t, q, n), h, atol=1e-5)
    assert not np.allclose(displacement(t, np.c_[r * np.cos(th), r * np.sin(th), z + 0.5 * lam], n), h)
    assert h.min() >= 0 and h.max() <= 0.2 + 1e-6


def test_rough_seeded():
    rng = np.random.default_rng(3)
    p = rng.uniform(-20, 20, (20000, 3))
    n = np.tile([0.0, 0.0, 1.0], (len(p), 1))
    a = displacement(Texture("rough", 0.2, 1.5, seed=4), p, n)
    np.testing.assert_array_equal(a, displacement(Texture("rough", 0.2, 1.5, seed=4), p, n))
    assert not np.allclose(a, displacement(Texture("rough", 0.2, 1.5, seed=5), p, n))
    assert 0.3 <= a.max() - a.min() <= 0.5  # ≈ 2A


def test_texture_validation():
    with pytest.raises(ValueError):
        Texture("bumpy")
    with pytest.raises(ValueError):
        Texture("ribbed", -0.1)
    assert Texture("ribbed", 0.1, 1.0, (0.0, 0.0, 2.0)).direction == (0.0, 0.0, 1.0)


def test_resolvable_by():
    assert resolvable_by(Texture("ribbed", 0.1, 2.5)) == "markers"
    assert resolvable_by(Texture("ribbed", 0.1, 1.0)) == "image"
    assert resolvable_by(Texture("ribbed", 0.1, 0.3)) == "neither"
    assert resolvable_by(Texture("smooth")) == "neither"
    assert resolvable_by(Texture("threaded", 0.1, 1.0), marker_pitch=0.4) == "markers"
    assert resolvable_by(Texture("knurled", 0.1, 2.0)) == "image"  # ridge spacing λ/√2 = 1.41 mm
    for kind in NON_SMOOTH:
        assert resolvable_by(Texture(kind, 0.1, 1.0)) in ("markers", "image", "neither")


# --------------------------------------------------------------------------- sampling


@pytest.mark.parametrize("name", ["sphere_r10", "hex_bolt_M8x34", "ball_rough", "sponge_block", "hex_nut_M6", "can_soda"])
def test_sample_surface(name):
    o = L.get_object(name)
    center = o.vertices[np.argmin(o.vertices[:, 2])]
    radius, n = 6.0, 3000
    p, nrm = sample_surface(o, center, radius, n, jax.random.key(0), facing=(0.0, 0.0, -1.0))
    assert p.shape == (n, 3) and nrm.shape == (n, 3)
    amp = o.texture.amplitude
    # a kept face's centroid is within radius + its longest edge, and its points within one more edge
    assert np.linalg.norm(p - center, axis=1).max() <= radius + 2 * L.MAX_EDGE + amp + 1e-4
    assert (nrm @ np.array([0.0, 0.0, -1.0]) > surface.FACING_MIN).all()
    # on the mesh surface, up to the texture relief (float32 coordinates)
    _, dist, _ = trimesh.proximity.closest_point(o.to_trimesh(), p[:500])
    assert dist.max() <= amp + 1e-4
    # deterministic for a given key, different for another
    p2, _ = sample_surface(o, center, radius, n, jax.random.key(0), facing=(0.0, 0.0, -1.0))
    np.testing.assert_array_equal(p, p2)
    assert not np.allclose(p, sample_surface(o, center, radius, n, jax.random.key(1), facing=(0.0, 0.0, -1.0))[0])


def test_sample_surface_far_away_raises():
    o = L.get_object("sphere_r4")
    with pytest.raises(ValueError, match="sphere_r4"):
        sample_surface(o, (100.0, 0.0, 0.0), 5.0, 10, jax.random.key(0))


def test_sample_surface_area_weighted():
    o = L.get_object("sphere_r10")
    p, _ = sample_surface(o, (0.0, 0.0, 0.0), 20.0, 40000, jax.random.key(1))
    # uniform on a sphere: z is uniform in [-r, r] (stratified draws: within a few percent)
    hist, _ = np.histogram(p[:, 2], bins=8, range=(-10, 10))
    assert hist.min() > 0.95 * hist.mean() and hist.max() < 1.05 * hist.mean()


def test_one_table_samples_each_object_as_alone():
    # Touches of different objects share one table under vmap: each sees only its own faces.
    names = ["sphere_r10", "hex_nut_M6", "ball_rough"]
    objects = [L.get_object(k) for k in names]
    table = surface.build_table(objects)
    centers = np.stack([o.vertices[np.argmin(o.vertices[:, 2])] for o in objects]).astype(np.float32)
    facing = np.tile(np.float32([0.0, 0.0, -1.0]), (3, 1))
    keys = jax.random.split(jax.random.key(3), 3)
    batched = jax.jit(jax.vmap(lambda i, c, f, k: surface.sample(table, i, c, f, 6.0, 2000, k)))
    pts, _, area = batched(np.arange(3), centers, facing, keys)
    for i, o in enumerate(objects):
        alone, _, area_alone = surface.sample(surface.build_table((o,)), 0, centers[i], facing[i], 6.0, 2000, keys[i])
        np.testing.assert_allclose(pts[i], alone, atol=1e-5)
        np.testing.assert_allclose(area[i], area_alone, rtol=1e-5)


def test_textures_run_traced_per_object():
    # The traced path (TextureParams, every kind evaluated, one selected) equals the per-kind one.
    rng = np.random.default_rng(7)
    p = rng.uniform(-6, 6, (2000, 3))
    n = rng.normal(size=(2000, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    for kind in NON_SMOOTH + ("smooth",):
        t = Texture(kind, 0.15, 1.3, (0.0, 0.6, 0.8), seed=2)
        traced = jax.jit(displacement)(texture_params(t), p, n)
        np.testing.assert_allclose(traced, displacement(t, p, n), atol=1e-6, err_msg=kind)


# --------------------------------------------------------------------------- loader


def _write(obj, path, scale=1.0):
    m = obj.to_trimesh()
    m.apply_scale(scale)
    m.export(str(path))


@pytest.mark.parametrize("ext", ["stl", "obj", "ply"])
def test_loader_round_trip(tmp_path, ext):
    obj = L.get_object("hex_nut_M8")
    _write(obj, tmp_path / f"nut.{ext}", scale=1e-3)
    for units in ("m", "auto"):
        got = load_mesh(tmp_path / f"nut.{ext}", units=units)
        np.testing.assert_allclose(got.extents, obj.extents, rtol=1e-5)
        assert got.shape_class == "irregular" and got.texture_class == "unknown" and got.category == "loaded"
        assert got.consistent_normals
        assert got.name == "nut"
    _write(obj, tmp_path / f"mm.{ext}")
    np.testing.assert_allclose(load_mesh(tmp_path / f"mm.{ext}", units="auto").extents, obj.extents, rtol=1e-5)
    np.testing.assert_allclose(load_mesh(tmp_path / f"nut.{ext}", units="cm").extents, obj.extents * 1e-2, rtol=1e-5)


def test_loader_open_mesh(tmp_path):
    m = L.get_object("sphere_r10").to_trimesh()
    keep = np.ones(len(m.faces), bool)
    keep[:200] = False
    open_mesh = trimesh.Trimesh(m.vertices, m.faces[keep], process=False)
    open_mesh.export(str(tmp_path / "open.stl"))
    o = load_mesh(tmp_path / "open.stl", units="mm")
    assert not o.consistent_normals
    p, _ = sample_surface(o, o.vertices[0], 5.0, 100, jax.random.key(0), facing=(0.0, 0.0, 1.0))
    assert p.shape == (100, 3)


def test_loader_errors(tmp_path):
    (tmp_path / "empty.stl").write_bytes(b"")
    with pytest.raises(ValueError, match="empty.stl"):
        load_mesh(tmp_path / "empty.stl")
    (tmp_path / "garbage.ply").write_bytes(b"this is not a mesh \x00\x01\x02" * 10)
    with pytest.raises(ValueError, match="garbage.ply"):
        load_mesh(tmp_path / "garbage.ply")
    _write(L.get_object("sphere_r4"), tmp_path / "ok.stl")
    with pytest.raises(ValueError, match="ok.stl"):
        load_mesh(tmp_path / "ok.stl", units="inch")
    with pytest.raises(ValueError, match="ok.stl"):
        load_mesh(tmp_path / "ok.stl", shape_class="blob")
    empty = tmp_path / "nothing"
    empty.mkdir()
    (empty / "readme.txt").write_text("no meshes")
    with pytest.raises(ValueError):
        load_mesh_folder(empty)


@pytest.mark.parametrize("ascii_stl", [False, True])
def test_loader_names_a_truncated_stl(tmp_path, ascii_stl):
    whole = tmp_path / "whole.stl"
    mesh = L.get_object("sphere_r4").to_trimesh()
    if ascii_stl:
        whole.write_text(trimesh.exchange.stl.export_stl_ascii(mesh))
    else:
        mesh.export(str(whole))
    assert len(load_mesh(whole, units="mm").faces) == len(mesh.faces)
    half = tmp_path / "half.stl"
    half.write_bytes(whole.read_bytes()[: whole.stat().st_size // 2])
    with pytest.raises(ValueError, match=r"half\.stl: truncated or corrupt"):
        load_mesh(half, units="mm")


def test_loader_folder_tags(tmp_path):
    _write(L.get_object("sphere_r4"), tmp_path / "a.stl")
    _write(L.get_object("hex_nut_M6"), tmp_path / "b.obj")
    (tmp_path / "notes.txt").write_text("skipped")
    (tmp_path / "tags.json").write_text(json.dumps({"b": {"shape": "nut", "texture": "threaded", "category": "industrial"}}))
    objs = load_mesh_folder(tmp_path, units="mm")
    assert [o.name for o in objs] == ["a", "b"]
    assert (objs[0].shape_class, objs[0].texture_class, objs[0].category) == ("irregular", "unknown", "loaded")
    assert (objs[1].shape_class, objs[1].texture_class, objs[1].category) == ("nut", "threaded", "industrial")
    assert objs[1].texture.amplitude == 0.0  # a tag only: loaded geometry carries its own relief
    (tmp_path / "tags.json").write_text(json.dumps({"a": {"texture": "fuzzy"}}))
    with pytest.raises(ValueError, match=r"a\.stl.*fuzzy"):
        load_mesh_folder(tmp_path, units="mm")


def test_ycb_meshes():
    if not YCB.is_dir() or not any(YCB.glob("*.stl")):
        pytest.skip(f"no YCB meshes (*.stl) in {YCB}: the test reads shared/meshes/ycb in a shared/ folder beside the checkout")
    objs = load_mesh_folder(YCB)
    assert len(objs) >= 1
    for o in objs:
        ext = o.extents
        assert 10.0 <= ext.max() <= 500.0 and ext.min() > 1.0, (o.name, ext)
        assert np.isfinite(o.vertices).all()
        c = o.vertices[np.argmin(o.vertices[:, 2])]
        p, _ = sample_surface(o, c, 10.0, 1000, jax.random.key(0), facing=(0.0, 0.0, -1.0))
        assert p.shape == (1000, 3)
