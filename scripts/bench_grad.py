"""What the taped pose loss costs beside the estimator's analytic one, in one process.

    WARP_CACHE_PATH=$(mktemp -d) python scripts/bench_grad.py [--hypotheses 1,2016] [--repeat 20]

On a dense synthetic cloud of the generated tool (``warp_touch.pose.synthetic``, seed 1; its
contacts, free-space points and the estimator's last stage's scales and weights): the first
launch of ``pose_system`` (the forward-only module's compile when the Warp cache is empty),
the first taped launch after ``enable_gradients()`` (the modules compiled again, with
adjoints), then the median wall time of ``pose_system`` untaped and taped (``apply_twist`` at
xi = 0, ``robust_loss``, the backward pass) for each batch size, and how far the taped twist
gradient is from the analytic one.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import warp as wp

from warp_touch import kernels
from warp_touch.differentiable import LossSetup
from warp_touch.kernels import pose_loss, pose_tape
from warp_touch.pose.estimator import PoseConfig, prepare_model, to_transforms
from warp_touch.pose.synthetic import make_cloud
from warp_touch.shapes import tool_shape


def _median(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--hypotheses", default="1,2016")
    parser.add_argument("--repeat", type=int, default=20)
    args = parser.parse_args()
    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    tool = tool_shape()
    cloud = make_cloud(tool.vertices, tool.faces, "dense", seed=1)
    config = PoseConfig()
    model = prepare_model(tool.vertices, tool.faces, config)
    setup, pts, nrm = LossSetup.from_estimator(model, cloud.points, cloud.normals, cloud.free_space, config=config)
    points, normals = (wp.array(a, dtype=wp.vec3) for a in (pts, nrm))
    print(f"{len(pts)} contacts, {setup.free.shape[0]} free balls")

    def system(poses):
        h = poses.shape[0]
        loss = wp.zeros((h, 4), dtype=float)
        grad = wp.zeros((h, 4), dtype=wp.spatial_vector)
        jtj = wp.zeros(h, dtype=wp.spatial_matrix)
        pose_loss.pose_system(setup.sdf, setup.exact, setup.max_dist, poses, setup.pivot, points, normals, setup.contact_offset,
                              setup.free, setup.ray_origin, setup.ray_target, setup.sigma, setup.weight, loss, grad, jtj)
        wp.synchronize()

    def taped(poses):
        h = poses.shape[0]
        xi = wp.zeros(h, dtype=wp.spatial_vector, requires_grad=True)
        tape = wp.Tape()
        with tape:
            moved = pose_tape.apply_twist(xi, setup.pivot, poses)
            loss = pose_loss.robust_loss(setup.sdf, setup.exact, setup.max_dist, moved, points, normals, setup.contact_offset,
                                         setup.free, setup.ray_origin, setup.ray_target, setup.sigma, setup.weight)
        tape.backward(grads={loss: wp.ones(loss.shape, dtype=float)})
        wp.synchronize()
        return xi.grad.numpy()

    rng = np.random.default_rng(0)
    sizes = [int(h) for h in args.hypotheses.split(",")]
    batches = {}
    for h in sizes:
        rot = np.repeat(cloud.object_pose[None, :3, :3], h, axis=0)
        trans = cloud.object_pose[None, :3, 3] + rng.normal(0.0, 0.002, (h, 3))
        batches[h] = to_transforms(rot, trans)
    start = time.perf_counter()
    system(batches[sizes[0]])
    print(f"first pose_system launch (forward-only module): {time.perf_counter() - start:.2f} s")
    kernels.enable_gradients()
    start = time.perf_counter()
    taped_grad = taped(batches[sizes[0]])
    print(f"first taped launch (the modules with adjoints): {time.perf_counter() - start:.2f} s")
    h = sizes[0]
    loss = wp.zeros((h, 4), dtype=float)
    grad = wp.zeros((h, 4), dtype=wp.spatial_vector)
    jtj = wp.zeros(h, dtype=wp.spatial_matrix)
    pose_loss.pose_system(setup.sdf, setup.exact, setup.max_dist, batches[h], setup.pivot, points, normals, setup.contact_offset,
                          setup.free, setup.ray_origin, setup.ray_target, setup.sigma, setup.weight, loss, grad, jtj)
    analytic = grad.numpy().sum(axis=1)
    print(f"taped twist gradient vs the analytic one: largest difference {np.abs(taped_grad - analytic).max() / np.abs(analytic).max():.1e} of the largest component")
    for h in sizes:
        t_system = _median(lambda: system(batches[h]), args.repeat)
        t_taped = _median(lambda: taped(batches[h]), args.repeat)
        print(f"H={h}: pose_system {1e3 * t_system:.2f} ms, taped with backward {1e3 * t_taped:.2f} ms ({t_taped / t_system:.2f}x)")


if __name__ == "__main__":
    main()
