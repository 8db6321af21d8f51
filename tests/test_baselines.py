import numpy as np
import open3d as o3d
import pytest
import trimesh

from conftest import CONCAVE_MESHES, concave_mesh
from warp_touch.errors import InputError
from warp_touch.metrics import add, sample_surface
from warp_touch.pose import baselines, synthetic


@pytest.fixture(scope="module", params=CONCAVE_MESHES)
def drill(request):
    o3d.utility.set_max_threads(1)
    return concave_mesh(request.param).to_trimesh()


def _pose(seed):
    rng = np.random.default_rng(seed)
    pose = np.eye(4)
    pose[:3, :3] = trimesh.transformations.random_rotation_matrix(rng.random(3))[:3, :3]
    pose[:3, 3] = rng.uniform(-0.1, 0.1, 3)
    return pose


def _model_points(mesh):
    # ADD on independent trimesh samples (not the baselines' own model samples)
    return trimesh.sample.sample_surface(mesh, 2000, seed=5)[0]


@pytest.mark.parametrize("method", [baselines.multistart_icp, baselines.fpfh_ransac_icp])
def test_recovers_a_noise_free_pose_from_a_complete_cloud(drill, method):
    # 400 exact surface points all around the drill (other samples than the registration target)
    pose = _pose(1)
    p, n = sample_surface(drill.vertices, drill.faces, 400, seed=123)
    result = method(p @ pose[:3, :3].T + pose[:3, 3], n @ pose[:3, :3].T, drill.vertices, drill.faces, seed=0)
    assert result.pose.shape == (4, 4)
    np.testing.assert_allclose(result.pose[3], [0, 0, 0, 1])
    assert add(result.pose, pose, _model_points(drill)) < 0.001
    assert result.score > 0.95 and result.time_s > 0.0


def test_multistart_icp_recovers_a_noise_free_partial_cloud(drill, monkeypatch):
    monkeypatch.setattr(synthetic, "POSITION_SIGMA", 0.0)
    monkeypatch.setattr(synthetic, "NORMAL_SIGMA", 0.0)
    cloud = synthetic.make_cloud(drill.vertices, drill.faces, "dense", seed=0)
    result = baselines.multistart_icp(cloud.points, cloud.normals, drill.vertices, drill.faces, seed=0, starts=32)
    assert add(result.pose, cloud.object_pose, _model_points(drill)) < 0.001


def test_bad_clouds_are_input_errors(drill):
    p = np.zeros((2, 3))
    with pytest.raises(InputError, match="at least 3"):
        baselines.multistart_icp(p, p + [0, 0, 1], drill.vertices, drill.faces)
    p = np.random.default_rng(0).normal(size=(10, 3))
    p[3, 1] = np.nan
    with pytest.raises(InputError, match="NaN"):
        baselines.fpfh_ransac_icp(p, np.ones((10, 3)) / np.sqrt(3), drill.vertices, drill.faces)


def test_bench_rows_and_json(monkeypatch, capsys, tmp_path):
    import argparse
    import json

    from warp_touch.pose import bench

    # the baselines only (ours has its own tests); a cube, one trial per density
    monkeypatch.setattr(bench, "_methods", lambda device: {
        "multistart_icp": lambda c, v, f, seed: baselines.multistart_icp(c.points, c.normals, v, f, seed, starts=8).pose})
    args = argparse.Namespace(trials=1, objects="cube", json=True, plot=str(tmp_path / "case.png"), seed=0, device=None,
                              ycb_dir=None)
    assert bench.run(args) == 0
    rows = json.loads(capsys.readouterr().out)["rows"]
    expected = [("cube", d) for d in bench.DENSITIES] + [("ALL", d) for d in bench.DENSITIES]
    assert [(r["object"], r["density"]) for r in rows] == expected
    for r in rows:
        assert r["bench"] == "pose" and r["method"] == "multistart_icp" and r["trials"] == 1
        # one case: the AUC is the closed form of its ADD-S
        assert r["auc_add_s"] == pytest.approx(1 - min(r["add_s_m"], 0.1) / 0.1)
        assert r["max_add_s_m"] == pytest.approx(r["add_s_m"]) and r["median_s"] > 0.0
    assert (tmp_path / "case.png").stat().st_size > 10000
    args.objects = "teapot"
    with pytest.raises(InputError, match="unknown objects teapot"):
        bench.run(args)


def test_bench_runs_without_our_estimator(monkeypatch, capsys):
    import warp_touch.pose
    from warp_touch.pose import bench

    monkeypatch.delattr(warp_touch.pose, "estimate")
    assert list(bench._methods(None)) == ["multistart_icp", "fpfh_ransac_icp"]
    assert "ours is missing" in capsys.readouterr().err
