"""The on-disk cache: hand models built from a URDF and distance grids, read back identical,
keyed by everything they are built from, rebuilt when an entry is damaged; and the commands'
lazy imports (Newton, trimesh, torch, Open3D only where needed)."""

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from warp_touch import cache, hand, objects, sdf
from warp_touch.assets import ASSET_DIR
from warp_touch.hand import HandModel

BUILT_IN = ASSET_DIR / "ability_hand_right.urdf"
BOX = '<box size="0.014 0.052 0.011"/>'
"""The first collision box of the built-in URDF's palm, which the mesh variant replaces."""


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv(cache.CACHE_ENV, str(tmp_path / "cache"))


def _assert_same_hand(a: HandModel, b: HandModel) -> None:
    for field in dataclasses.fields(HandModel):
        x, y = getattr(a, field.name), getattr(b, field.name)
        if hasattr(x, "numpy"):
            assert x.dtype == y.dtype and x.shape == y.shape, field.name
            np.testing.assert_array_equal(x.numpy(), y.numpy(), err_msg=field.name)
        elif isinstance(x, np.ndarray):
            np.testing.assert_array_equal(x, y, err_msg=field.name)
        else:
            assert x == y, field.name


def _hand_files() -> list[Path]:
    folder = cache.cache_root() / "hand"
    return sorted(folder.iterdir()) if folder.is_dir() else []


def _no_build(*args):
    raise AssertionError("the hand was built although its cache entry should have been read")


def _mesh_urdf(folder: Path, extents=(0.014, 0.052, 0.011)) -> Path:
    """The built-in URDF with the palm's first collision box replaced by an STL mesh of a box."""
    folder.mkdir(parents=True, exist_ok=True)
    trimesh.creation.box(extents=extents).export(folder / "palm_part.stl")
    text = BUILT_IN.read_text()
    assert text.count(BOX) == 1
    path = folder / "hand.urdf"
    path.write_text(text.replace(BOX, '<mesh filename="palm_part.stl"/>'))
    return path


@pytest.mark.parametrize("side", ["right", "left"])  # the left hand has palm FSRs (K = 4), the right none
def test_cached_hand_is_identical_and_read_without_building(side, monkeypatch):
    fresh = HandModel.build(side, device="cpu", thumb_rotator=0.0, cache=False)
    assert _hand_files() == []
    first = HandModel.build(side, device="cpu", thumb_rotator=0.0)
    assert len(_hand_files()) == 1
    monkeypatch.setattr(hand, "_hand_arrays", _no_build)
    second = HandModel.build(side, device="cpu", thumb_rotator=0.0)
    _assert_same_hand(fresh, first)
    _assert_same_hand(fresh, second)
    assert not [f for f in _hand_files() if f.suffix != ".npz"]


def test_mesh_urdf_cached_and_keyed_by_its_mesh_file(tmp_path, monkeypatch):
    path = _mesh_urdf(tmp_path / "a")
    fresh = HandModel.build("right", device="cpu", urdf_path=path, cache=False)
    HandModel.build("right", device="cpu", urdf_path=path)
    with monkeypatch.context() as m:
        m.setattr(hand, "_hand_arrays", _no_build)
        _assert_same_hand(fresh, HandModel.build("right", device="cpu", urdf_path=path))
    args = ((0.012, 0.008, 0.005), None, 0)
    key = hand.hand_cache_key(path, *args)
    # a larger mesh under the same name: a new key and a hand built from the new mesh
    trimesh.creation.box(extents=(0.02, 0.06, 0.015)).export(path.parent / "palm_part.stl")
    assert hand.hand_cache_key(path, *args) != key
    bigger = HandModel.build("right", device="cpu", urdf_path=path)
    assert len(_hand_files()) == 2
    assert bigger.proxy_pos.shape[0] > fresh.proxy_pos.shape[0]


def test_key_covers_urdf_code_and_parameters(tmp_path, monkeypatch):
    args = ((0.012, 0.008, 0.005), 0.0, 0)
    key = hand.hand_cache_key(BUILT_IN, *args)
    assert len(key) == 32 and hand.hand_cache_key(BUILT_IN, *args) == key
    assert hand.hand_cache_key(BUILT_IN, (0.012, 0.008, 0.004), 0.0, 0) != key
    assert hand.hand_cache_key(BUILT_IN, args[0], None, 0) != key
    assert hand.hand_cache_key(BUILT_IN, args[0], 0.0, 1) != key
    # the URDF's bytes: the thumb flexor's upper limit (its first 0..1.74 joint) changed, and
    # the hand built from it follows
    text = BUILT_IN.read_text()
    limit = 'lower="0" upper="1.74"'
    changed = tmp_path / "changed.urdf"
    changed.write_text(text.replace(limit, 'lower="0" upper="1.5"', 1))
    assert hand.hand_cache_key(changed, *args) != key
    before = HandModel.build("right", device="cpu", thumb_rotator=0.0).finger_s_max.numpy()
    after = HandModel.build("right", device="cpu", urdf_path=changed, thumb_rotator=0.0).finger_s_max.numpy()
    assert before[0] == pytest.approx(1.74) and after[0] == pytest.approx(1.5)
    np.testing.assert_array_equal(after[1:], before[1:])
    # the code that builds: this module's source
    source = tmp_path / "hand.py"
    source.write_text(Path(hand.__file__).read_text() + "\n# changed\n")
    monkeypatch.setattr(hand, "__file__", str(source))
    assert hand.hand_cache_key(BUILT_IN, *args) != key
    # files named by URI (Newton resolves them by its own rules) and malformed XML: not cached
    uri = tmp_path / "uri.urdf"
    uri.write_text(text.replace(BOX, '<mesh filename="package://hand/palm_part.stl"/>'))
    assert hand.hand_cache_key(uri, *args) is None
    broken = tmp_path / "broken.urdf"
    broken.write_text(text[: len(text) // 2])
    assert hand.hand_cache_key(broken, *args) is None


def _damage(path: Path, how: str) -> None:
    data = path.read_bytes()
    if how == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif how == "bit flip":
        flipped = bytearray(data)
        flipped[len(data) // 3] ^= 0xFF
        path.write_bytes(bytes(flipped))
    elif how == "empty":
        path.write_bytes(b"")
    elif how == "text":
        path.write_text("not an archive")
    elif how == "missing array":
        arrays = cache.read_npz(path)
        del arrays["proxy_region"]
        np.savez(path, **arrays)
    elif how == "short array":
        arrays = cache.read_npz(path)
        arrays["proxy_normal"] = arrays["proxy_normal"][:-1]
        np.savez(path, **arrays)


@pytest.mark.parametrize("how", ["truncated", "bit flip", "empty", "text", "missing array", "short array"])
def test_damaged_hand_entry_is_rebuilt(how):
    fresh = HandModel.build("right", device="cpu", cache=False)
    HandModel.build("right", device="cpu")
    (entry,) = _hand_files()
    _damage(entry, how)
    _assert_same_hand(fresh, HandModel.build("right", device="cpu"))
    assert _hand_files() == [entry]
    assert hand._well_shaped(cache.read_npz(entry))


def test_unwritable_cache_warns_and_still_builds(tmp_path, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    monkeypatch.setenv(cache.CACHE_ENV, str(blocker))
    with pytest.warns(UserWarning, match="cannot cache the hand model"):
        built = HandModel.build("right", device="cpu")
    _assert_same_hand(built, HandModel.build("right", device="cpu", cache=False))


@pytest.mark.parametrize("how", ["truncated", "bit flip"])
def test_damaged_grid_entry_is_rebuilt(how):
    mesh = objects.make_primitive("cuboid", (0.05, 0.06, 0.07))
    first = sdf.bake_grid(mesh, spacing=0.003)
    (entry,) = sdf.cache_dir().iterdir()
    _damage(entry, how)
    np.testing.assert_array_equal(sdf.bake_grid(mesh, spacing=0.003).values, first.values)
    assert cache.read_npz(entry) is not None


def test_read_npz():
    path = cache.cache_root() / "x" / "entry.npz"
    assert cache.read_npz(path) is None
    cache.write_npz_atomic(path, a=np.arange(3), b=np.eye(2))
    arrays = cache.read_npz(path)
    assert sorted(arrays) == ["a", "b"]
    np.testing.assert_array_equal(arrays["b"], np.eye(2))
    np.save(path.with_suffix(".npy"), np.arange(3))
    assert cache.read_npz(path.with_suffix(".npy")) is None
    assert sorted(p.name for p in path.parent.iterdir()) == ["entry.npy", "entry.npz"]  # no temporary files


def test_commands_import_only_what_they_need():
    """With the hand cached, the modules of explore and estimate-pose and the hand's build
    import none of Newton, torch, rsl-rl, Open3D (ball pivoting, off by default, imports it
    when it runs) and matplotlib (pictures import it)."""
    HandModel.build("right", device="cpu", thumb_rotator=0.0)
    assert _last_line_of_fresh_process(
        "import warp_touch.explore, warp_touch.pose.command\n"
        "from warp_touch.hand import HandModel\n"
        "HandModel.build('right', device='cpu', thumb_rotator=0.0)\n"
        "print(sorted(m for m in ('newton', 'torch', 'open3d', 'rsl_rl', 'matplotlib') if m in sys.modules))\n"
    ) == "[]"


def _last_line_of_fresh_process(code: str) -> str:
    """The last line ``code`` prints in a fresh Python process (``sys`` imported, Warp quiet), which must succeed."""
    prelude = "import sys\nimport warp as wp\nwp.config.log_level = wp.LOG_WARNING\n"
    out = subprocess.run([sys.executable, "-c", prelude + code], capture_output=True, text=True, env=dict(os.environ),
                         timeout=300)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip().splitlines()[-1]


def test_link_shapes_cached_identical_and_read_without_newton():
    """The hands' link collision shapes (the holder's obstacle boxes, the drop of contacts on it):
    written on the first parse of the URDF, read back identical (also after the entry is
    damaged: rebuilt), and read from the cache by a fresh process without importing Newton."""
    from warp_touch import hand_links

    left = HandModel.build("left", device="cpu")
    hand_links._urdf_link_shapes.cache_clear()
    parsed = hand_links.link_shapes(left)  # Newton's parse of the URDF, written to the cache
    (entry,) = sorted((cache.cache_root() / "link_shapes").iterdir())

    def same(a, b):
        assert list(a) == list(b)
        for name in a:
            assert [s[0] for s in a[name]] == [s[0] for s in b[name]], name
            for x, y in zip(a[name], b[name]):
                for u, v in zip(x[1:4], y[1:4]):
                    np.testing.assert_array_equal(u, v, err_msg=name)

    assert set(parsed) == set(hand_links.LINK_NAMES) and all(s[0] == "box" for link in parsed.values() for s in link)
    hand_links._urdf_link_shapes.cache_clear()
    same(parsed, hand_links.link_shapes(left))
    entry.write_bytes(b"not an npz archive")
    hand_links._urdf_link_shapes.cache_clear()
    same(parsed, hand_links.link_shapes(left))
    assert cache.read_npz(entry) is not None  # rewritten whole
    assert _last_line_of_fresh_process(
        "from warp_touch.hand import HandModel\n"
        "from warp_touch.holder import link_boxes\n"
        "boxes = link_boxes(HandModel.build('left', device='cpu'))\n"
        "print(len(boxes), 'newton' in sys.modules)\n"
    ) == f"{len(hand_links.LINK_NAMES)} False"
    hand_links._urdf_link_shapes.cache_clear()
