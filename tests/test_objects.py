import warnings

import numpy as np
import pytest
import trimesh
from conftest import YCB_DEV, require_shared

from warp_touch import objects
from warp_touch.errors import InputError


def _box(extents=(0.1, 0.08, 0.06)) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=extents)


@pytest.mark.parametrize("name", list(objects.PRIMITIVES))
def test_named_primitives_are_watertight_with_documented_sizes(name):
    spec = objects.PRIMITIVES[name]
    mesh = objects.load_object(name)
    tm = mesh.to_trimesh()
    assert tm.is_watertight and tm.is_winding_consistent
    assert mesh.source == f"primitive:{name}" and mesh.watertight
    lo, hi = objects.PRIMITIVE_EXTENT_RANGE
    assert np.all(mesh.extent >= lo - 1e-9) and np.all(mesh.extent <= hi + 1e-9)
    if spec.kind == "cuboid":
        np.testing.assert_allclose(mesh.extent, spec.size, atol=1e-12)
        assert mesh.volume == pytest.approx(np.prod(spec.size), rel=1e-9)
    elif spec.kind == "cylinder":
        r, h = spec.size
        n = objects.CYLINDER_SECTIONS
        np.testing.assert_allclose(mesh.extent, [2 * r, 2 * r, h], atol=1e-12)
        assert mesh.volume == pytest.approx(0.5 * n * r * r * np.sin(2 * np.pi / n) * h, rel=1e-9)
    else:
        (r,) = spec.size
        np.testing.assert_allclose(np.linalg.norm(mesh.vertices, axis=1), r, rtol=1e-9)
        assert 0.97 * 4 / 3 * np.pi * r**3 < mesh.volume < 4 / 3 * np.pi * r**3
    np.testing.assert_allclose(mesh.centroid, 0.0, atol=1e-9)
    assert objects.DEMO_OBJECT in objects.PRIMITIVES


def test_random_primitives_cover_kinds_in_range_and_are_seeded():
    lo, hi = objects.PRIMITIVE_EXTENT_RANGE
    kinds = set()
    for mesh in (objects.random_primitive(np.random.default_rng(s)) for s in range(30)):
        assert mesh.to_trimesh().is_watertight
        assert np.all(mesh.extent >= lo * (1 - 1e-3)) and np.all(mesh.extent <= hi * (1 + 1e-9))
        kinds.add(mesh.name.split("_")[0])
    assert kinds == {"cuboid", "cylinder", "sphere"}
    a = objects.random_primitive(np.random.default_rng(7))
    b = objects.random_primitive(np.random.default_rng(7))
    assert a.sha == b.sha and a.name == b.name


def test_make_primitive_rejects_bad_input():
    with pytest.raises(InputError, match="kind"):
        objects.make_primitive("torus", 0.05)
    with pytest.raises(InputError, match="size values"):
        objects.make_primitive("cuboid", (0.1, 0.1))
    with pytest.raises(InputError, match="positive"):
        objects.make_primitive("sphere", -0.1)


def test_object_mesh_properties_match_trimesh():
    tm = _box()
    tm.apply_translation([0.3, -0.2, 0.1])
    mesh = objects.ObjectMesh("b", tm.vertices, tm.faces, "test")
    assert mesh.volume == pytest.approx(tm.volume, rel=1e-12)
    np.testing.assert_allclose(mesh.centroid, tm.center_mass, atol=1e-12)
    np.testing.assert_allclose(mesh.extent, tm.extents, atol=1e-12)
    moved = objects.ObjectMesh("b", tm.vertices + [1e-6, 0, 0], tm.faces, "test")
    assert mesh.sha != moved.sha
    assert mesh.sha == objects.ObjectMesh("c", tm.vertices.copy(), tm.faces.copy(), "x").sha


def test_ycb_dev_meshes_load_watertight_in_file_frame():
    paths = sorted(require_shared(YCB_DEV).glob("*.obj"))
    assert len(paths) == 7
    for path in paths:
        mesh = objects.load_mesh(path)
        ref = trimesh.load(path, force="mesh")
        assert mesh.watertight and mesh.name == path.stem and mesh.source == str(path)
        assert 10_000 <= len(mesh.faces) <= 16_384
        np.testing.assert_allclose(mesh.bounds, ref.bounds, atol=1e-9)
        assert mesh.volume == pytest.approx(ref.volume, rel=1e-6)
        np.testing.assert_allclose(mesh.centroid, ref.center_mass, atol=1e-6)


def test_load_mesh_scale_and_frame(tmp_path):
    tm = _box((100.0, 80.0, 60.0))
    tm.apply_translation([500.0, 0.0, -20.0])
    path = tmp_path / "mm_box.stl"
    tm.export(path)
    mesh = objects.load_mesh(path, scale=0.001)
    np.testing.assert_allclose(mesh.bounds, tm.bounds * 0.001, atol=1e-9)
    with pytest.raises(InputError, match=r"millimetres: pass --scale 0\.001"):
        objects.load_mesh(path)
    with pytest.raises(InputError, match=r"0\.0001 m across \(scaled by 1e-06\).*check --scale"):
        objects.load_mesh(path, scale=1e-6)


def test_load_mesh_concatenates_scenes(tmp_path):
    a = _box((0.05, 0.05, 0.05))
    b = _box((0.05, 0.05, 0.05))
    b.apply_translation([0.1, 0.0, 0.0])
    path = tmp_path / "two.glb"
    trimesh.Scene([a, b]).export(path)
    mesh = objects.load_mesh(path)
    assert len(mesh.faces) == 24 and mesh.watertight
    np.testing.assert_allclose(mesh.extent, [0.15, 0.05, 0.05], atol=1e-6)


@pytest.mark.parametrize(
    "content, pattern",
    [
        (None, "not found: check the path"),
        (b"this is \x00 not a mesh", "no triangles"),
        (b"v 0 0 0\nv nan 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 3 4\nf 1 4 2\nf 2 4 3\n", "NaN or infinite"),
        (b"v 0 0 0\nv 0.1 0 0\nv 0.1 0.1 0\nv 0 0.1 0\nf 1 2 3\nf 1 3 4\n", "no volume"),
    ],
    ids=["missing", "junk", "nan", "flat"],
)
def test_load_mesh_errors(tmp_path, content, pattern):
    path = tmp_path / "bad.obj"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(InputError, match=pattern) as info:
        objects.load_mesh(path)
    assert "\n" not in str(info.value)


def test_load_mesh_rejects_unknown_format_and_bad_scale(tmp_path):
    path = tmp_path / "bad.xyz"
    path.write_text("1 2\n")
    with pytest.raises(InputError, match="cannot read mesh"):
        objects.load_mesh(path)
    with pytest.raises(InputError, match="--scale"):
        objects.load_mesh(tmp_path / "x.obj", scale=0.0)


def test_small_hole_is_repaired(tmp_path):
    tm = _box()
    path = tmp_path / "hole.obj"
    trimesh.Trimesh(tm.vertices, tm.faces[2:], process=False).export(path)
    assert not trimesh.load(path, force="mesh").is_watertight
    mesh = objects.load_mesh(path)
    assert mesh.watertight
    assert mesh.volume == pytest.approx(tm.volume, rel=1e-9)


def test_inside_out_mesh_is_turned_outward(tmp_path):
    tm = _box()
    path = tmp_path / "inverted.stl"
    trimesh.Trimesh(tm.vertices, tm.faces[:, ::-1], process=False).export(path)
    raw = trimesh.load(path, force="mesh", process=False)
    assert raw.volume < 0 and not raw.is_watertight  # STL: inverted, one vertex copy per face corner
    mesh = objects.load_mesh(path)
    assert mesh.watertight and len(mesh.vertices) == 8
    assert mesh.volume == pytest.approx(tm.volume, rel=1e-6)  # STL stores float32


def test_open_mesh_loads_with_warning(tmp_path):
    tm = trimesh.creation.cylinder(radius=0.03, height=0.1, sections=32)
    keep = np.abs(tm.triangles_center[:, 2]) < 0.049
    path = tmp_path / "open.obj"
    trimesh.Trimesh(tm.vertices, tm.faces[keep], process=False).export(path)
    with pytest.warns(UserWarning, match="not watertight"):
        mesh = objects.load_mesh(path)
    assert not mesh.watertight


def test_ycb_folder_layouts_and_object_resolution(tmp_path, monkeypatch):
    flat_root = tmp_path / "flat"  # the layout of ../shared/assets/ycb_dev: one ID.obj per object
    flat_root.mkdir()
    for key, size in (("003_cracker_box", (0.06, 0.16, 0.21)), ("011_banana", (0.04, 0.18, 0.04))):
        _box(size).export(flat_root / f"{key}.obj")
    flat = objects.load_ycb_folder(flat_root)
    assert set(flat) == {"003_cracker_box", "011_banana"}
    std = tmp_path / "ycb"
    (std / "077_rubiks_cube" / "google_16k").mkdir(parents=True)
    _box((0.057, 0.057, 0.057)).export(std / "077_rubiks_cube" / "google_16k" / "textured.obj")
    assert objects.load_ycb_folder(std) == {"077_rubiks_cube": std / "077_rubiks_cube" / "google_16k" / "textured.obj"}
    cube = objects.load_object("rubiks_cube", ycb_root=std)
    assert cube.name == "077_rubiks_cube"
    np.testing.assert_allclose(cube.extent, 0.057, atol=1e-9)
    monkeypatch.setenv(objects.YCB_ENV, str(flat_root))
    for key in ("003_cracker_box", "003", "cracker_box"):
        assert objects.load_object(key).name == "003_cracker_box"
    assert objects.load_object(str(flat["011_banana"])).name == "011_banana"
    with pytest.raises(InputError, match="unknown object 'teapot'"):
        objects.load_object("teapot")
    with pytest.raises(InputError, match="not found"):
        objects.load_ycb_folder(tmp_path / "nowhere")


def test_objects_from_args_and_primitive_scale():
    class Args:
        object = ["box", "sphere"]
        mesh = None
        scale = 0.5

    meshes = objects.objects_from_args(Args)
    np.testing.assert_allclose(meshes[0].extent, 0.5 * np.array(objects.PRIMITIVES["box"].size), atol=1e-12)
    assert [m.name for m in meshes] == ["box", "sphere"]


def test_run_list_prints_every_primitive(capsys):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert objects.run_list(None) == 0
    out = capsys.readouterr().out
    for name, spec in objects.PRIMITIVES.items():
        assert name in out and spec.kind in out
    assert "demo default" in out

