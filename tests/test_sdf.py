import numpy as np
import open3d as o3d
import pytest
import trimesh
import warp as wp
from conftest import CONCAVE_MESHES, concave_mesh

from warp_touch import objects, sdf
from warp_touch.kernels import sdf as sdf_kernels

SPACING = 0.003
GRID_ERROR = np.sqrt(3.0) * SPACING


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv(sdf.CACHE_ENV, str(tmp_path / "cache"))


def _wp_inputs(points, device, index=0):
    points = wp.array(np.asarray(points, dtype=np.float32), dtype=wp.vec3, device=device)
    return wp.full(points.shape[0], index, dtype=wp.int32, device=device), points


def _box_sdf(p, half):
    q = np.abs(p) - half
    return np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0)


def _grid_box_distance(p, grid):
    lo = grid.origin
    hi = lo + grid.spacing * (np.array(grid.values.shape) - 1)
    return np.linalg.norm(p - np.clip(p, lo, hi), axis=1)


def _sample_categories(rng, half, pad, n=4000):
    """Points inside, outside (in the grid), within 4 mm of the surface, and outside the grid."""
    inside = rng.uniform(-half, half, (n, 3)) * 0.95
    outside = rng.uniform(-half - pad, half + pad, (n, 3))
    surface = rng.uniform(-half, half, (n, 3))
    axis = rng.integers(3, size=n)
    surface[np.arange(n), axis] = np.sign(rng.standard_normal(n)) * half[axis]
    near = surface + rng.uniform(-0.004, 0.004, (n, 3))
    far = rng.standard_normal((n, 3))
    far = far / np.linalg.norm(far, axis=1, keepdims=True) * rng.uniform(0.2, 0.5, (n, 1))
    return {"inside": inside, "outside": outside, "near": near, "far": far}


def test_box_matches_analytic_distance(device):
    size = np.array([0.09, 0.06, 0.12])
    half = size / 2
    mesh = objects.make_primitive("cuboid", size)
    model = sdf.ObjectSDF.build([mesh], spacing=SPACING, device=device)
    grid = model.grids[0]
    rng = np.random.default_rng(1)
    for name, p in _sample_categories(rng, half, sdf.DEFAULT_PADDING).items():
        d = model.query_distance(0, p)
        ref = _box_sdf(p, half)
        exact = np.abs(ref) < model.band
        np.testing.assert_allclose(d[exact], ref[exact], atol=2e-6, err_msg=name)
        np.testing.assert_array_equal(np.sign(d[np.abs(ref) > 1e-5]), np.sign(ref[np.abs(ref) > 1e-5]), err_msg=name)
        outside_grid = _grid_box_distance(p, grid)
        bound = GRID_ERROR + outside_grid + 1e-6
        assert np.all(np.abs(d - ref) <= bound), name
        assert np.all(d[outside_grid > 0] >= ref[outside_grid > 0] - GRID_ERROR), name
        lower, upper = (b.numpy() for b in sdf_kernels.query_distance_bounds(model.data, *_wp_inputs(p, device)))
        assert np.all(lower <= ref + 1e-6) and np.all(ref <= upper + 1e-6), name
        assert np.all((upper - lower)[outside_grid == 0] <= 2 * GRID_ERROR + 1e-6), name
    assert name == "far" and np.all(outside_grid > 0)


@wp.kernel
def _distance_near_kernel(sdf_data: sdf_kernels.ObjectSDFData, points: wp.array(dtype=wp.vec3), within: float, exact: bool,
                          out: wp.array(dtype=wp.float32)):
    n = wp.tid()
    out[n] = sdf_kernels.object_distance_near(sdf_data, 0, points[n], within, exact)


@wp.kernel
def _surface_within_kernel(sdf_data: sdf_kernels.ObjectSDFData, points: wp.array(dtype=wp.vec3), radius: float,
                           out: wp.array(dtype=wp.int32)):
    n = wp.tid()
    out[n] = wp.where(sdf_kernels.object_surface_within(sdf_data, 0, points[n], radius), 1, 0)


def _trilinear_numpy(grid: sdf.SDFGrid, points: np.ndarray) -> np.ndarray:
    """NumPy trilinear interpolation of the grid's node values at points inside the grid box."""
    u = (points - grid.origin) / grid.spacing
    i = np.clip(np.floor(u).astype(int), 0, np.array(grid.values.shape) - 2)
    f = u - i
    out = np.zeros(len(points))
    for corner in np.ndindex(2, 2, 2):
        c = np.array(corner)
        w = np.prod(np.where(c == 1, f, 1.0 - f), axis=1)
        out += w * grid.values[i[:, 0] + c[0], i[:, 1] + c[1], i[:, 2] + c[2]]
    return out


def _box_and_points(device, seed: int):
    """(half extents, ObjectSDF of a 9 x 6 x 12 cm box, sample points of every category)."""
    size = np.array([0.09, 0.06, 0.12])
    model = sdf.ObjectSDF.build([objects.make_primitive("cuboid", size)], spacing=SPACING, device=device)
    points = np.concatenate(list(_sample_categories(np.random.default_rng(seed), size / 2, sdf.DEFAULT_PADDING).values()))
    return size / 2, model, points


@pytest.mark.parametrize("exact", [True, False])
def test_distance_near_is_the_distance_near_the_surface_and_the_lower_bound_elsewhere(device, exact):
    """``object_distance_near`` against the box's analytic distance and the queries it fuses:
    with ``exact`` the exact distance near the surface and the grid's lower bound elsewhere;
    without, a NumPy trilinear interpolation of the grid (plus the distance to the grid box)."""
    half, model, points = _box_and_points(device, seed=2)
    within = 0.004
    index, wp_points = _wp_inputs(points, device)
    out = wp.empty(len(points), dtype=wp.float32, device=device)
    wp.launch(_distance_near_kernel, dim=len(points), inputs=[model.data, wp_points, within, exact, out], device=device)
    near = out.numpy()
    ref = _box_sdf(points, half)
    if exact:
        lower = sdf_kernels.query_distance_bounds(model.data, index, wp_points)[0].numpy()
        close = lower <= within
        assert 1000 < close.sum() < len(points) - 1000
        np.testing.assert_array_equal(near[~close], lower[~close])
        assert np.all(near[~close] <= ref[~close] + 1e-6)
        np.testing.assert_array_equal(near[close], model.query_distance(0, points)[close])
        band = np.abs(ref) < model.band
        np.testing.assert_allclose(near[band], ref[band], atol=2e-6)
    else:
        grid = model.grids[0]
        upper = grid.origin + grid.spacing * (np.array(grid.values.shape) - 1)
        clamped = np.clip(points, grid.origin, upper)
        expected = _trilinear_numpy(grid, clamped) + np.linalg.norm(points - clamped, axis=1)
        np.testing.assert_allclose(near, expected, atol=2e-6)
        inside_box = _grid_box_distance(points, grid) == 0
        assert inside_box.sum() > 1000 and (~inside_box).sum() > 100
        assert np.all(np.abs(near[inside_box] - ref[inside_box]) <= GRID_ERROR + 1e-6)


def test_surface_within_matches_the_analytic_distance(device):
    half, model, points = _box_and_points(device, seed=3)
    radius = 0.0016
    _, wp_points = _wp_inputs(points, device)
    out = wp.empty(len(points), dtype=wp.int32, device=device)
    wp.launch(_surface_within_kernel, dim=len(points), inputs=[model.data, wp_points, radius, out], device=device)
    distance = np.abs(_box_sdf(points, half))
    clear = np.abs(distance - radius) > 1e-6
    assert 100 < (distance[clear] <= radius).sum() < clear.sum() - 100
    np.testing.assert_array_equal(out.numpy()[clear].astype(bool), distance[clear] <= radius)


def test_sphere_matches_analytic_distance_and_normal(device):
    radius = 0.045
    tm = trimesh.creation.icosphere(subdivisions=5, radius=radius)
    mesh = objects.ObjectMesh("fine_sphere", tm.vertices, tm.faces, "test")
    facet_error = radius - np.abs(np.einsum("ij,ij->i", tm.face_normals, tm.triangles_center)).min()
    model = sdf.ObjectSDF.build([mesh], spacing=SPACING, device=device)
    rng = np.random.default_rng(2)
    directions = rng.standard_normal((6000, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    band = sdf.DEFAULT_BAND
    r = np.concatenate(
        [rng.uniform(0.0, radius, 2000), rng.uniform(radius - band, radius + band, 2000), rng.uniform(radius, 0.1, 2000)]
    )
    p = directions * r[:, None]
    ref = r - radius
    d, g = model.query_distance_grad(0, p)
    exact = np.abs(ref) < model.band - facet_error
    assert exact.sum() > 1500
    assert np.abs(d[exact] - ref[exact]).max() <= facet_error + 1e-6
    assert np.abs(d - ref).max() <= GRID_ERROR + facet_error + 1e-6
    np.testing.assert_array_equal(np.sign(d[np.abs(ref) > facet_error]), np.sign(ref[np.abs(ref) > facet_error]))
    np.testing.assert_allclose(np.linalg.norm(g, axis=1), 1.0, atol=1e-4)
    cos = np.einsum("ij,ij->i", g, directions)
    assert cos[exact].min() > np.cos(0.05)
    away_from_centre = r > 4 * SPACING
    assert cos[away_from_centre].min() > np.cos(0.5)


def test_gradient_matches_finite_differences_of_distance(device):
    mesh = objects.make_primitive("cylinder", (0.04, 0.1))
    model = sdf.ObjectSDF.build([mesh], spacing=SPACING, device=device)
    rng = np.random.default_rng(3)
    p = rng.uniform(-0.08, 0.08, (2000, 3))
    d, g = model.query_distance_grad(0, p)
    h = 2e-4
    fd = np.stack(
        [
            (model.query_distance(0, p + h * e).astype(np.float64) - model.query_distance(0, p - h * e)) / (2 * h)
            for e in np.eye(3)
        ],
        axis=1,
    )
    fd_norm = np.linalg.norm(fd, axis=1)
    # stencils straddling the exact band's edge or the medial axis see a jump or a kink
    smooth = (fd_norm > 0.9) & (fd_norm < 1.1)
    assert smooth.sum() > 1000
    cos = np.einsum("ij,ij->i", g[smooth], fd[smooth] / fd_norm[smooth, None])
    assert np.quantile(cos, 0.02) > 0.99


def _open3d_signed_distance(mesh, points):
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    return scene.compute_signed_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


def _brute_force_distance(mesh, points):
    """Unsigned distance to every triangle (trimesh's closest-point formula), minimum per point."""
    tri = mesh.vertices[mesh.faces]
    out = np.empty(len(points))
    for i, p in enumerate(points):
        cp = trimesh.triangles.closest_point(tri, np.broadcast_to(p, (len(tri), 3)))
        out[i] = np.linalg.norm(cp - p, axis=1).min()
    return out


@pytest.mark.parametrize("name", CONCAVE_MESHES)
def test_concave_mesh_matches_reference_near_surface(device, name):
    mesh = concave_mesh(name)
    model = sdf.ObjectSDF.build([mesh], device=device)
    tm = mesh.to_trimesh()
    rng = np.random.default_rng(4)
    surface, face = trimesh.sample.sample_surface(tm, 20000, seed=4)
    offset = rng.uniform(-model.band, model.band, 20000)
    p = surface + offset[:, None] * tm.face_normals[face]
    d, g = model.query_distance_grad(0, p)
    ref = _open3d_signed_distance(mesh, p)
    exact = np.abs(ref) < model.band
    assert exact.mean() > 0.95
    assert np.abs(d[exact] - ref[exact]).max() < 2e-4
    clear = np.abs(ref) > 1e-4
    np.testing.assert_array_equal(np.sign(d[clear]), np.sign(ref[clear]))
    lower, upper = (b.numpy() for b in sdf_kernels.query_distance_bounds(model.data, *_wp_inputs(p, device)))
    assert np.all(lower <= ref + 1e-6) and np.all(ref <= upper + 1e-6)
    brute = _brute_force_distance(mesh, p[:200])
    np.testing.assert_allclose(np.abs(d[:200]), brute, atol=2e-6)
    np.testing.assert_allclose(np.linalg.norm(g, axis=1), 1.0, atol=1e-4)


@pytest.mark.parametrize("name", ["box"] + CONCAVE_MESHES)
def test_baked_signs_match_winding_number(name, device):
    """The fast normal test gets some node signs wrong on every one of these meshes; the
    Lipschitz repair must leave exactly the winding number's signs."""
    mesh = objects.load_object(name) if name == "box" else concave_mesh(name)
    wp_mesh = sdf.make_wp_mesh(mesh, device)
    origin, step, dims = sdf.grid_layout(mesh, 0.004)
    axes = [origin[a] + step * np.arange(dims[a]) for a in range(3)]
    nodes = wp.array(np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3), dtype=wp.vec3, device=device)
    max_dist = 1.0
    normal = sdf_kernels.bake_grid(wp_mesh, nodes, max_dist)[0].numpy()
    winding = sdf_kernels.bake_grid(wp_mesh, nodes, max_dist, winding=True)[0].numpy()
    clear = np.abs(winding) > 1e-5
    assert np.any(np.sign(normal[clear]) != np.sign(winding[clear]))
    np.testing.assert_allclose(np.abs(normal), np.abs(winding), atol=1e-6)
    baked = sdf.bake_grid(mesh, 0.004, device=device, cache=False).values.reshape(-1)
    np.testing.assert_array_equal(np.sign(baked[clear]), np.sign(winding[clear]))
    np.testing.assert_allclose(baked, winding, atol=1e-6)


def test_several_objects_by_index(device):
    box = objects.make_primitive("cuboid", (0.05, 0.07, 0.09))
    ball = objects.make_primitive("sphere", 0.03)
    model = sdf.ObjectSDF.build([box, ball, box], spacing=SPACING, device=device)
    assert model.num_objects == 3
    starts = model.grid_start.numpy()
    sizes = [g.values.size for g in model.grids]
    np.testing.assert_array_equal(starts, np.concatenate([[0], np.cumsum(sizes)[:-1]]))
    rng = np.random.default_rng(5)
    p = rng.uniform(-0.06, 0.06, (3000, 3))
    index = rng.integers(3, size=3000).astype(np.int32)
    d = model.query_distance(index, p)
    for o in range(3):
        np.testing.assert_array_equal(d[index == o], model.query_distance(o, p[index == o]))
    ref_box = _box_sdf(p, np.array([0.025, 0.035, 0.045]))
    sel = (index != 1) & (np.abs(ref_box) < model.band)
    np.testing.assert_allclose(d[sel], ref_box[sel], atol=2e-6)


def test_kernel_launch_with_warp_arrays(device):
    mesh = objects.make_primitive("cuboid", (0.06, 0.06, 0.06))
    model = sdf.ObjectSDF.build([mesh], spacing=SPACING, device=device)
    p = np.array([[0.0, 0.0, 0.0], [0.031, 0.0, 0.0], [0.0, 0.0, -0.05], [0.2, 0.0, 0.0]], dtype=np.float32)
    points = wp.array(p, dtype=wp.vec3, device=device)
    index = wp.zeros(4, dtype=wp.int32, device=device)
    d = sdf_kernels.query_distance(model.data, index, points).numpy()
    np.testing.assert_allclose(d[:3], [-0.03, 0.001, 0.02], atol=2e-6)
    assert d[3] >= 0.17 - GRID_ERROR
    d2, g = sdf_kernels.query_distance_grad(model.data, index, points)
    np.testing.assert_array_equal(d2.numpy(), d)
    np.testing.assert_allclose(g.numpy()[1:3], [[1, 0, 0], [0, 0, -1]], atol=1e-5)


def test_open_mesh_sign_from_winding_number(tmp_path, device):
    tm = trimesh.creation.cylinder(radius=0.03, height=0.1, sections=32)
    keep = tm.triangles_center[:, 2] < 0.049
    path = tmp_path / "open_top.obj"
    trimesh.Trimesh(tm.vertices, tm.faces[keep], process=False).export(path)
    with pytest.warns(UserWarning):
        mesh = objects.load_mesh(path)
    model = sdf.ObjectSDF.build([mesh], spacing=SPACING, device=device)
    d = model.query_distance(0, [[0.0, 0.0, 0.0], [0.0, 0.0, -0.045], [0.0, 0.0, -0.06], [0.04, 0.0, 0.0]])
    np.testing.assert_allclose(d, [-0.03 * np.cos(np.pi / 32), -0.005, 0.01, 0.01], atol=1e-3)


def test_cache_round_trip_and_key(tmp_path):
    mesh = objects.make_primitive("cuboid", (0.05, 0.06, 0.07))
    first = sdf.bake_grid(mesh, spacing=SPACING)
    files = list(sdf.cache_dir().iterdir())
    assert [f.name for f in files] == [sdf.grid_key(mesh, SPACING) + ".npz"]
    assert sdf.cache_dir() == tmp_path / "cache" / "sdf"
    second = sdf.bake_grid(mesh, spacing=SPACING)
    np.testing.assert_array_equal(first.values, second.values)
    np.testing.assert_array_equal(first.origin, second.origin)
    assert first.spacing == second.spacing
    fresh = sdf.bake_grid(mesh, spacing=SPACING, cache=False)
    np.testing.assert_array_equal(first.values, fresh.values)
    files[0].write_bytes(b"truncated")
    np.testing.assert_array_equal(sdf.bake_grid(mesh, spacing=SPACING).values, first.values)
    moved = objects.ObjectMesh(mesh.name, mesh.vertices + [0.0, 0.0, 1e-7], mesh.faces, mesh.source)
    keys = {sdf.grid_key(mesh, SPACING), sdf.grid_key(moved, SPACING), sdf.grid_key(mesh, 0.002), sdf.grid_key(mesh, SPACING, 0.05)}
    assert len(keys) == 4
    assert not [f for f in sdf.cache_dir().iterdir() if f.suffix != ".npz"]


def test_unwritable_cache_warns_and_still_bakes(tmp_path, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    monkeypatch.setenv(sdf.CACHE_ENV, str(blocker))
    mesh = objects.make_primitive("sphere", 0.03)
    with pytest.warns(UserWarning, match="cannot cache"):
        grid = sdf.bake_grid(mesh, spacing=SPACING)
    np.testing.assert_array_equal(grid.values, sdf.bake_grid(mesh, spacing=SPACING, cache=False).values)


def test_nan_point_gives_nan_not_a_crash(device):
    model = sdf.ObjectSDF.build([objects.make_primitive("sphere", 0.03)], spacing=SPACING, device=device)
    d = model.query_distance(0, [[np.nan, 0.0, 0.0], [0.0, 0.0, 0.0]])
    assert np.isnan(d[0]) and d[1] == pytest.approx(-0.03, abs=1e-3)


def test_grid_layout_pads_and_caps_node_count():
    mesh = objects.make_primitive("cuboid", (0.1, 0.05, 0.02))
    origin, spacing, dims = sdf.grid_layout(mesh, 0.002, 0.03)
    assert spacing == 0.002
    lo, hi = mesh.bounds
    assert np.all(origin <= lo - 0.03 + 1e-12) and np.all(origin + spacing * (dims - 1) >= hi + 0.03 - 1e-12)
    big = objects.make_primitive("cuboid", (1.5, 0.1, 0.1))
    _, spacing, dims = sdf.grid_layout(big, 0.002, 0.03)
    assert dims.max() <= sdf.MAX_NODES_PER_AXIS and spacing > 0.002


@pytest.mark.parametrize("name", CONCAVE_MESHES)
def test_exact_sign_near_concave_features_agrees_with_containment(device, name):
    """Points near a mesh's concave edges get the sign of Open3D's independent ray-casting
    occupancy (a vote of 7 rays); the angle-weighted normal test alone flips some there."""
    mesh = concave_mesh(name)
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    rng = np.random.default_rng(11)
    concave = tm.face_adjacency_edges[~tm.face_adjacency_convex]
    mid = tm.vertices[concave].mean(axis=1)
    mid = mid[rng.choice(len(mid), min(len(mid), 4000), replace=False)]
    direction = rng.normal(size=mid.shape)
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    pts = mid + rng.uniform(0.0005, 0.003, (len(mid), 1)) * direction
    if name == "035_power_drill":  # and around two places where the simulator once recorded such a flipped sign
        for centre in ([-0.0626, -0.0208, -0.0704], [-0.0615, -0.0240, 0.0588]):
            pts = np.concatenate([pts, centre + rng.uniform(-0.006, 0.006, (2000, 3))])
    pts = pts.astype(np.float32)
    grid = sdf.ObjectSDF.build([mesh], band=0.0025, device=device)
    d = grid.query_distance(np.zeros(len(pts), dtype=np.int32), pts)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices, o3d.core.float32), o3d.core.Tensor(mesh.faces, o3d.core.uint32))
    inside = scene.compute_occupancy(o3d.core.Tensor(pts), nsamples=7).numpy() > 0.5
    # within 0.5 mm of a crease the exact query's sign may still flip (the grid cannot tell
    # there); that is inside the simulator's contact tolerance
    far_enough = np.abs(d) > 5e-4
    assert np.array_equal((d < 0)[far_enough], inside[far_enough])


@wp.kernel
def _grid_lookup_kernel(sdf_data: sdf_kernels.ObjectSDFData, points: wp.array(dtype=wp.vec3), measured: wp.array(dtype=wp.vec3),
                        distance: wp.array(dtype=wp.float32), grad: wp.array(dtype=wp.vec3), nearest: wp.array(dtype=wp.vec3),
                        matching: wp.array(dtype=wp.vec3)):
    n = wp.tid()
    d, g = sdf_kernels.object_grid_distance_grad(sdf_data, 0, points[n])
    distance[n] = d
    grad[n] = g
    nearest[n] = sdf_kernels.object_node_normal(sdf_data, 0, points[n])
    matching[n] = sdf_kernels.object_matching_normal(sdf_data, 0, points[n], wp.vec3(0.0, 0.0, 1.0), measured[n])


def _grid_lookup(model, points, measured, device):
    n = len(points)
    out = [wp.empty(n, dtype=dtype, device=device) for dtype in (wp.float32, wp.vec3, wp.vec3, wp.vec3)]
    wp.launch(_grid_lookup_kernel, dim=n, inputs=[model.data, _wp_inputs(points, device)[1], _wp_inputs(measured, device)[1]],
              outputs=out, device=device)
    return [a.numpy().astype(np.float64) for a in out]


def test_grid_lookup_matches_numpy(device):
    """The estimator's grid-only lookup: trilinear value plus the distance to the box, its
    gradient (central differences of the NumPy interpolation), and the nearest node's and best
    matching corner's normals (a random normal field, so that any indexing slip shows)."""
    model = sdf.ObjectSDF.build([objects.make_primitive("cylinder", (0.06, 0.1))], spacing=0.006, padding=0.02, device=device,
                                normals=True)
    grid = model.grids[0]
    rng = np.random.default_rng(3)
    field = rng.normal(size=grid.normals.shape).astype(np.float32)
    model.grid_normal.assign(field.reshape(-1, 3) / np.linalg.norm(field.reshape(-1, 3), axis=1, keepdims=True))
    lo = grid.origin
    hi = lo + grid.spacing * (np.array(grid.values.shape) - 1)
    p = rng.uniform(lo - 0.03, hi + 0.03, (3000, 3))
    u = (np.clip(p, lo, hi) - lo) / grid.spacing
    frac = u - np.floor(u)
    p = p[np.all(np.minimum(frac, 1.0 - frac) > 0.01, axis=1)]  # the gradient jumps across cell faces
    measured = rng.normal(size=p.shape)
    measured /= np.linalg.norm(measured, axis=1, keepdims=True)
    d, g, nearest, matching = _grid_lookup(model, p, measured, device)

    def reference(x):
        clamped = np.clip(x, lo, hi)
        return _trilinear_numpy(grid, clamped) + np.linalg.norm(x - clamped, axis=1)

    np.testing.assert_allclose(d, reference(p), atol=2e-6)
    step = 1e-5
    fd = np.stack([(reference(p + step * e) - reference(p - step * e)) / (2 * step) for e in np.eye(3)], axis=1)
    np.testing.assert_allclose(g, fd, atol=2e-3)
    normals = model.grid_normal.numpy().reshape(grid.normals.shape)
    u = (np.clip(p, lo, hi) - lo) / grid.spacing
    np.testing.assert_array_equal(nearest, normals[tuple(np.rint(u).astype(int).T)])
    base = np.minimum(np.floor(u).astype(int), np.array(grid.values.shape) - 2)
    candidates = np.stack([normals[tuple((base + c).T)] for c in np.ndindex(2, 2, 2)] + [np.tile([0.0, 0.0, 1.0], (len(p), 1))], 1)
    best = candidates[np.arange(len(p)), np.argmax(np.einsum("nkc,nc->nk", candidates, measured), axis=1)]
    np.testing.assert_allclose(matching, best, atol=1e-7)


def test_baked_normals_are_the_closest_faces(device):
    """On a box, every node whose closest surface point lies inside one face (by a clear margin)
    carries that face's outward normal, the symmetry-plane nodes the sign repair re-baked included."""
    size = np.array([0.09, 0.06, 0.12])
    half = size / 2
    grid = sdf.bake_grid(objects.make_primitive("cuboid", size), 0.004, 0.02, device=device, normals=True)
    axes = [grid.origin[a] + grid.spacing * np.arange(grid.values.shape[a]) for a in range(3)]
    x = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    q = np.abs(x) - half
    order = np.sort(q, axis=1)
    outside_one = (q > 0).sum(axis=1) == 1  # beyond exactly one face's plane: that face is closest
    inside_clear = np.all(q < 0, axis=1) & (order[:, 2] - order[:, 1] > 1e-4)
    face_axis = np.argmax(q, axis=1)
    pick = (outside_one & (order[:, 1] < -1e-4)) | inside_clear
    expected = np.zeros_like(x)
    expected[np.arange(len(x)), face_axis] = np.sign(x[np.arange(len(x)), face_axis])
    baked = grid.normals.reshape(-1, 3)
    assert pick.sum() > 0.5 * len(x)
    np.testing.assert_allclose(baked[pick], expected[pick], atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(baked, axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(grid.values.reshape(-1), _box_sdf(x, half), atol=2e-6)


def test_cache_keeps_normals_apart(tmp_path):
    mesh = objects.make_primitive("sphere", 0.03)
    plain = sdf.bake_grid(mesh, spacing=0.005)
    assert plain.normals is None
    with_normals = sdf.bake_grid(mesh, spacing=0.005, normals=True)
    assert sdf.grid_key(mesh, 0.005, normals=True) != sdf.grid_key(mesh, 0.005)
    assert len(list(sdf.cache_dir().iterdir())) == 2
    np.testing.assert_array_equal(with_normals.values, plain.values)
    cached = sdf.bake_grid(mesh, spacing=0.005, normals=True)
    np.testing.assert_array_equal(cached.normals, with_normals.normals)
    assert sdf.bake_grid(mesh, spacing=0.005).normals is None
