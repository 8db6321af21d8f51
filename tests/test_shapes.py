"""Generated shapes (``warp_touch.shapes``) checked with trimesh: closed, outward, connected,
within the primitives' size range, with the features their family promises."""

import numpy as np
import pytest
import trimesh

from warp_touch import objects
from warp_touch.errors import InputError
from warp_touch.shapes import SHAPE_FAMILIES, random_shape, tool_shape

DRAWS = 120


def test_generated_tool_is_a_closed_concave_solid():
    """The generated tool against trimesh: watertight, outward, centred on its volume centroid,
    with concave creases and a fin 4 mm thick (rays across it travel 4 mm inside)."""
    tool = tool_shape()
    tm = trimesh.Trimesh(tool.vertices, tool.faces, process=False)
    assert tm.is_watertight and tm.is_winding_consistent and tm.volume > 0
    np.testing.assert_allclose(tm.center_mass, 0.0, atol=1e-9)
    assert tool.volume == pytest.approx(tm.volume, rel=1e-9)
    assert (~tm.face_adjacency_convex).sum() > 50
    assert objects.MIN_EXTENT < tool.extent.max() < 0.25
    np.testing.assert_array_equal(tool_shape().vertices, tool.vertices)  # deterministic
    # the fin: rays along y on a 1 mm grid; a few hundred cross the solid on a chord of exactly 4 mm
    lo, hi = tool.bounds
    x, z = np.meshgrid(np.arange(lo[0], hi[0], 0.001), np.arange(lo[2], hi[2], 0.001), indexing="ij")
    origins = np.stack([x.ravel(), np.full(x.size, lo[1] - 0.01), z.ravel()], axis=1)
    hits, ray, _ = tm.ray.intersects_location(origins, np.tile([0.0, 1.0, 0.0], (len(origins), 1)))
    chords = []
    for r in np.unique(ray):
        y = np.sort(hits[ray == r, 1])
        if len(y) == 2:
            chords.append(y[1] - y[0])
    assert np.sum(np.abs(np.array(chords) - 0.004) < 1e-6) > 100


@pytest.fixture(scope="module")
def drawn():
    rng = np.random.default_rng(2024)
    return [random_shape(rng) for _ in range(DRAWS)]


def test_random_shapes_are_connected_closed_solids_in_the_size_range(drawn):
    lo, hi = objects.PRIMITIVE_EXTENT_RANGE
    for shape in drawn:
        tm = trimesh.Trimesh(shape.vertices, shape.faces, process=False)
        assert tm.is_watertight and tm.is_winding_consistent and tm.volume > 0, shape.name
        assert len(tm.split(only_watertight=False)) == 1, shape.name
        np.testing.assert_allclose(tm.center_mass, 0.0, atol=1e-9)
        assert np.all(tm.extents >= lo - 1e-9) and np.all(tm.extents <= hi + 1e-9), (shape.name, tm.extents)
        assert shape.name.split("_")[0] in SHAPE_FAMILIES and shape.source == f"generated:{shape.name}"


def test_random_shapes_are_distinct_seeded_and_cover_every_family(drawn):
    assert len({s.sha for s in drawn}) == DRAWS
    families = [s.name.split("_")[0] for s in drawn]
    for family in SHAPE_FAMILIES:
        assert families.count(family) >= DRAWS // 8, family
    again = np.random.default_rng(2024)
    for shape in drawn[:5]:
        np.testing.assert_array_equal(random_shape(again).vertices, shape.vertices)


def test_every_family_has_its_feature():
    """Unions and notches are concave (volume well below their convex hull's); a handle makes a
    hole through the shape (genus one: Euler characteristic 0); a deformation bends faces (more
    than 12 distinct face normals where a box or a cylinder's caps would have few)."""
    rng = np.random.default_rng(7)
    for family in SHAPE_FAMILIES:
        shapes = [random_shape(rng, family) for _ in range(8)]
        tms = [trimesh.Trimesh(s.vertices, s.faces, process=False) for s in shapes]
        ratio = np.array([tm.volume / tm.convex_hull.volume for tm in tms])
        if family == "union":
            assert np.median(ratio) < 0.9
        elif family == "notch":
            assert np.all(ratio < 0.999)
        elif family == "handle":
            assert all(tm.euler_number == 0 for tm in tms)
        else:
            assert all(len(np.unique(np.round(tm.face_normals, 2), axis=0)) > 12 for tm in tms)
    with pytest.raises(InputError, match="unknown shape family"):
        random_shape(rng, "teapot")
