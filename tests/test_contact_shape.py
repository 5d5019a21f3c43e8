"""The deformation-shape label (data.labels.contact_shape) on masks and presses whose shape is known."""

import jax
import numpy as np
import pytest

from fgcltp_jax import sensor
from fgcltp_jax.data import labels
from fgcltp_jax.objects import analytic
from fgcltp_jax.sensor.heightfield import NO_SURFACE

GS2 = sensor.get_profile("gelstereo2")
X, Y = np.meshgrid(*GS2.cell_centers())  # mm, sensor frame, on the contact grid


def disc(radius, center=(0.0, 0.0)):
    return np.hypot(X - center[0], Y - center[1]) <= radius


def bar(length, width, angle_deg=0.0, center=(0.0, 0.0)):
    a = np.deg2rad(angle_deg)
    dx, dy = X - center[0], Y - center[1]
    along, across = np.cos(a) * dx + np.sin(a) * dy, -np.sin(a) * dx + np.cos(a) * dy
    return (np.abs(along) <= length / 2) & (np.abs(across) <= width / 2)


def ellipse(a, b, angle_deg=0.0):
    t = np.deg2rad(angle_deg)
    along, across = np.cos(t) * X + np.sin(t) * Y, -np.sin(t) * X + np.cos(t) * Y
    return (along / a) ** 2 + (across / b) ** 2 <= 1.0


MASKS = {
    "point": disc(0.8),  # a 1.6 mm dot
    "round": disc(5.0),
    "ellipse": ellipse(5.0, 2.5, 30.0),
    "line": bar(14.0, 1.2, 60.0),
    "ring": disc(5.0) & ~disc(2.5),
    "multi-region": disc(2.0, (-5.0, 0.0)) | disc(2.0, (5.0, 0.0)),
    "irregular": bar(14.0, 2.4) | bar(14.0, 2.4, 90.0),  # a cross
}


_contact_shape = jax.jit(lambda mask: labels.contact_shape(GS2, mask))
measures_of = jax.jit(lambda mask: labels.patch_measures(GS2, mask))


def shape_of(mask):
    index, valid = _contact_shape(mask)
    return labels.SHAPE_CLASSES[int(index)] if bool(valid) else None


@pytest.fixture(scope="module")
def batched():
    """Every mask of MASKS through one jitted, vmapped call (the generator's way)."""
    masks = np.stack(list(MASKS.values()))
    index, valid = jax.jit(jax.vmap(lambda m: labels.contact_shape(GS2, m)))(masks)
    measures = jax.jit(jax.vmap(lambda m: labels.patch_measures(GS2, m)))(masks)
    return np.asarray(index), np.asarray(valid), jax.tree.map(np.asarray, measures)


def test_every_class_of_an_analytic_mask(batched):
    index, valid = batched[:2]
    assert valid.all()
    assert [labels.SHAPE_CLASSES[i] for i in index] == list(MASKS)
    assert set(MASKS) == set(labels.SHAPE_CLASSES)


def test_measures_match_the_geometry(batched):
    m = batched[2]
    k = {name: i for i, name in enumerate(MASKS)}
    assert m.extent_mm[k["round"]] == pytest.approx(10.0, rel=0.05)  # a disc's extent is its diameter
    assert m.elongation[k["round"]] == pytest.approx(1.0, abs=0.05) and m.fill[k["round"]] == pytest.approx(1.0, abs=0.03)
    assert m.elongation[k["ellipse"]] == pytest.approx(2.0, rel=0.05)
    assert m.hole_fraction[k["ring"]] == pytest.approx(0.25, abs=0.03)  # (2.5 / 5)^2
    assert m.regions[k["multi-region"]] == 2 and (np.delete(m.regions, k["multi-region"]) == 1).all()
    assert m.fill[k["irregular"]] < labels.FILL_MIN < m.fill[k["line"]]


def test_no_contact_is_invalid():
    index, valid = _contact_shape(np.zeros(GS2.grid, bool))
    assert int(index) == -1 and not bool(valid)


@pytest.mark.parametrize("angle", [0.0, 22.5, 45.0, 75.0])
def test_shape_does_not_depend_on_the_patch_orientation(angle):
    assert shape_of(bar(14.0, 1.2, angle)) == "line"
    assert shape_of(ellipse(5.0, 2.5, angle)) == "ellipse"


def test_gaps_below_the_closing_do_not_split_a_patch():
    # A disc cut by 1-cell grooves every 1.2 mm (a texture) is one round patch; two blobs 1 mm apart
    # are one region, 4 mm apart two.
    grooved = disc(5.0) & (np.arange(GS2.grid[1])[None, :] % 3 != 0)
    assert shape_of(grooved) == "round"
    near = disc(2.0, (-2.5, 0.0)) | disc(2.0, (2.5, 0.0))
    far = disc(2.0, (-4.0, 0.0)) | disc(2.0, (4.0, 0.0))
    assert measures_of(near).regions == 1 and shape_of(far) == "multi-region"


def test_specks_and_small_holes_change_nothing():
    speck = disc(5.0).copy()
    speck[2, 2] = speck[2, 3] = True  # two stray cells far from the patch: fewer than REGION_MIN_CELLS
    assert shape_of(speck) == "round"
    pinhole = disc(5.0) & ~disc(1.2)  # a hole of 6 % of the filled disc
    assert shape_of(pinhole) == "round"
    assert shape_of(disc(5.0) & ~disc(2.0)) == "ring"  # 16 %


def test_a_patch_cut_by_the_face_edge_has_no_hole():
    # A ring half off the face is a C: its inside reaches the edge, so it is not a ring.
    c = disc(5.0, (13.0, 0.0)) & ~disc(2.5, (13.0, 0.0))
    assert measures_of(c).hole_fraction == 0.0 and shape_of(c) != "ring"


def test_bad_mask_shape_is_an_error():
    with pytest.raises(ValueError, match="grid"):
        labels.patch_measures(GS2, np.zeros((10, 10), bool))


def test_sensor_presses_of_analytic_indenters():
    """The stored label of real sensor frames: the contact mask of a simulated press."""

    def punch(inside):
        return np.where(inside, 0.0, NO_SURFACE).astype(np.float32)

    presses = {
        "point": (analytic.sphere(GS2, 2.0), 0.2),
        "round": (analytic.sphere(GS2, 8.0), 1.0),
        "ellipse": (analytic.capsule(GS2, 5.0, 8.0, 0.5), 1.0),
        "line": (analytic.cylinder(GS2, 5.0, 0.3), 1.0),
        "ring": (punch(MASKS["ring"]), 0.5),
        "multi-region": (np.minimum(analytic.flat_punch(GS2, 2.0, (-5.0, 0.0)), analytic.flat_punch(GS2, 2.0, (5.0, 0.0))), 0.5),
        "irregular": (punch(MASKS["irregular"]), 0.5),
        None: (analytic.sphere(GS2, 8.0), 0.0),
    }
    heights = np.stack([h for h, _ in presses.values()])
    r = sensor.simulate(GS2, heights, sensor.Motion.make(depth=np.array([d for _, d in presses.values()])))
    lab = jax.jit(jax.vmap(lambda d, c, w: labels.compute(GS2, d, c, w)))(r.marker_displacement, r.contact_mask, r.wrench)  # one compile
    got = [labels.SHAPE_CLASSES[int(s)] if bool(v) else None for s, v in zip(lab.shape, lab.shape_valid)]
    assert got == list(presses)
    assert int(lab.shape[-1]) == -1


def test_classes_reads_the_shape_and_the_object_class():
    sample = {
        "depth": np.zeros(3), "area": np.zeros(3), "position_valid": np.array([True, True, False]),
        "position_region": np.array([4, 4, -1]), "slide_valid": np.zeros(3, bool), "slide_deg": np.full(3, np.nan),
        "twist_valid": np.zeros(3, bool), "twist_sign": np.zeros(3, int), "shape": np.array([4, 0, -1]),
        "shape_valid": np.array([True, True, False]), "object_class": np.array([2, 3, 3]),
        "texture": np.zeros(3, int), "texture_valid": np.ones(3, bool),
    }
    tasks = labels.classes(sample)
    y, valid, names = tasks["shape"]
    assert names == labels.SHAPE_CLASSES and names[y[0]] == "ring" and list(valid) == [True, True, False] and y[2] == -1
    y, valid, names = tasks["object"]
    assert list(y) == [2, 3, 3] and valid.all() and len(names) > len(labels.SHAPE_CLASSES)
    assert set(labels.PAPER_TASKS) == set(tasks) - {"object"}
