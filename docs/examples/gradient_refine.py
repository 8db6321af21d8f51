"""Refine a pose from a saved run by gradient descent through Warp's tape, beside the estimator.

    python docs/examples/gradient_refine.py RUN.npz --mesh PATH [--scale S] [--out POSE.json]
        [--start estimate|true] [--iterations N] [--seed S]

Runs ``warp_touch.pose.estimate`` on the run (its pose and time are printed), then starts from
the estimator's pose (``--start estimate``, the default) or the run's recorded true pose
(``--start true``) moved 1 cm along a random direction and turned 10 degrees about a random
axis (seeded), and descends the estimator's own robust loss (``warp_touch.differentiable``: the
Warp tape of the pose-loss kernels wrapped in a torch autograd function) with ``torch.optim.Adam``
on a twist. The loss follows the estimator's five stages (point scale 10 mm down to 1.5 mm,
grid distances first, then the exact mesh; the depth term off, as in the estimator), each for a
fifth of the iterations, the step size decaying from 2 mm / 0.02 rad to a thousandth of that.
Each iteration prints the loss and the ADD-S error to the estimator's pose (and to the true
pose when the run has one). ``--out`` writes the refined pose in ``estimate-pose``'s JSON form
(its score: exp(-(the final stage's loss, free term counted ``free_rank_factor`` times)),
without the estimator's uncovered-surface fraction). Bad input: one line on stderr, exit code 2.
"""

from __future__ import annotations

import sys
import time

import numpy as np
import torch
import warp as wp
from scipy.spatial.transform import Rotation

from warp_touch.cli import OneLineParser, int_at_least
from warp_touch.differentiable import LossSetup, pose_loss
from warp_touch.errors import InputError
from warp_touch.io import check_outputs, read_cloud
from warp_touch.kernels import pose_loss as pose_loss_kernels
from warp_touch.metrics import add_s, sample_model_points
from warp_touch.objects import load_mesh
from warp_touch.pose.command import pose_record, write_pose_json
from warp_touch.pose.estimator import PoseConfig, estimate, prepare_model
from warp_touch.pose.fit import fit_verdict

OFFSET_M = 0.01
OFFSET_DEG = 10.0


def perturbed(pose: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """``pose`` (4, 4) moved ``OFFSET_M`` along a random direction and turned ``OFFSET_DEG`` about a
    random axis through the object's origin."""
    axis, direction = rng.normal(size=(2, 3))
    out = pose.copy()
    out[:3, :3] = Rotation.from_rotvec(np.radians(OFFSET_DEG) * axis / np.linalg.norm(axis)).as_matrix() @ pose[:3, :3]
    out[:3, 3] += OFFSET_M * direction / np.linalg.norm(direction)
    return out


def _twisted(pose: np.ndarray, xi: np.ndarray, pivot: np.ndarray) -> np.ndarray:
    """(4, 4) pose moved by the left twist xi (6,) about pivot (``kernels.pose_tape.apply_twist``)."""
    out = pose.copy()
    dr = Rotation.from_rotvec(xi[3:]).as_matrix()
    out[:3, :3] = dr @ pose[:3, :3]
    out[:3, 3] = pivot + dr @ (pose[:3, 3] - pivot) + xi[:3]
    return out


def refine(setups, points, normals, start: np.ndarray, iterations: int, report) -> tuple[np.ndarray, np.ndarray]:
    """Adam on a twist of ``start`` (4, 4) through ``pose_loss``, ``iterations`` split evenly over
    ``setups`` (one ``LossSetup`` per stage, same pivot); ``report(i, stage, loss, pose)`` after
    each step. Returns the refined pose (4, 4) and its loss per term (4,) under the last setup."""
    pivot = setups[0].pivot
    pose7 = torch.tensor(np.concatenate([start[:3, 3], Rotation.from_matrix(start[:3, :3]).as_quat()])[None], dtype=torch.float32)
    pts, nrm = torch.from_numpy(points), torch.from_numpy(normals)
    twist = torch.zeros(1, 6, requires_grad=True)
    scale = torch.tensor([0.002] * 3 + [0.02] * 3)  # the step in metres and radians
    optimiser = torch.optim.Adam([twist], lr=1.0)
    schedule = torch.optim.lr_scheduler.LambdaLR(optimiser, lambda i: 1e-3 ** (i / max(iterations - 1, 1)))
    per_stage = max(iterations // len(setups), 1)
    for i in range(iterations):
        stage = min(i // per_stage, len(setups) - 1)
        optimiser.zero_grad()
        loss = pose_loss(setups[stage], twist * scale, pose7, pts, nrm).sum()
        loss.backward()
        optimiser.step()
        schedule.step()
        report(i, stage, float(loss.detach()), _twisted(start, (twist * scale).detach().numpy()[0].astype(np.float64), pivot))
    xi = (twist * scale).detach()
    terms = pose_loss(setups[-1], xi, pose7, pts, nrm).detach().numpy()[0]
    return _twisted(start, xi.numpy()[0].astype(np.float64), pivot), terms


def main(argv=None) -> int:
    parser = OneLineParser(prog="gradient_refine.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("run", help="run file (.npz) or contact cloud (.ply)")
    parser.add_argument("--mesh", required=True, help="the object's model mesh")
    parser.add_argument("--scale", type=float, default=1.0, help="metres per mesh unit (0.001 for a mesh in millimetres)")
    parser.add_argument("--out", help="write the refined pose in estimate-pose's JSON form")
    parser.add_argument("--start", choices=("estimate", "true"), default="estimate", help="pose to perturb (default: the estimator's)")
    parser.add_argument("--iterations", type=int_at_least(1), default=600)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    wp.config.log_level = wp.LOG_WARNING
    try:
        return _run(args)
    except InputError as e:
        print(f"gradient_refine: error: {e}", file=sys.stderr)
        return 2


def _run(args) -> int:
    check_outputs({"--out": args.out}, inputs=[args.run, args.mesh])
    cloud = read_cloud(args.run)
    mesh = load_mesh(args.mesh, args.scale)
    if args.start == "true" and cloud.object_pose is None:
        raise InputError(f"{args.run} has no recorded object_pose: use --start estimate")
    result = estimate(cloud.points, cloud.normals, mesh.vertices, mesh.faces, viewpoint_origin=cloud.viewpoint_origin,
                      free_space=cloud.free_space, seed=args.seed, contact_offset=cloud.contact_offset)
    model_points = sample_model_points(mesh.vertices, mesh.faces)
    truth = cloud.object_pose
    print(f"estimator: {result.time_s:.3f} s" + (f", ADD-S to the true pose {1e3 * add_s(result.pose, truth, model_points):.3f} mm" if truth is not None else ""))

    config = PoseConfig()
    model = prepare_model(mesh.vertices, mesh.faces, config)
    setups = []
    for stage in range(len(config.stages)):
        setup, points, normals = LossSetup.from_estimator(model, cloud.points, cloud.normals, cloud.free_space,
                                                          cloud.contact_offset, config, stage=stage, seed=args.seed)
        setups.append(setup)
    start = perturbed(result.pose if args.start == "estimate" else truth, np.random.default_rng(args.seed))

    def report(i, stage, loss, pose):
        line = f"iteration {i + 1:4d}  stage {stage + 1}  loss {loss:.5f}  ADD-S to the estimator's pose {1e3 * add_s(pose, result.pose, model_points):7.3f} mm"
        if truth is not None:
            line += f"  to the true pose {1e3 * add_s(pose, truth, model_points):7.3f} mm"
        print(line)

    print(f"start: {OFFSET_M * 1e3:.0f} mm and {OFFSET_DEG:.0f} degrees off the {'estimator' if args.start == 'estimate' else 'true'} pose, "
          f"ADD-S to the estimator's pose {1e3 * add_s(start, result.pose, model_points):.3f} mm")
    begin = time.perf_counter()
    pose, terms = refine(setups, points, normals, start, args.iterations, report)
    elapsed = time.perf_counter() - begin
    line = f"gradient descent: {elapsed:.3f} s for {args.iterations} iterations, ADD-S to the estimator's pose {1e3 * add_s(pose, result.pose, model_points):.3f} mm"
    if truth is not None:
        line += f", to the true pose {1e3 * add_s(pose, truth, model_points):.3f} mm (estimator: {1e3 * add_s(result.pose, truth, model_points):.3f} mm)"
    print(line)
    if args.out:
        terms = terms.astype(np.float64)
        score = float(np.exp(-(terms.sum() + (config.free_rank_factor - 1.0) * terms[pose_loss_kernels.TERM_FREE])))
        fit = fit_verdict(pose, cloud.points, mesh.vertices, mesh.faces, cloud.contact_offset)
        write_pose_json(args.out, pose_record(pose, score, elapsed, fit, truth, mesh.vertices, mesh.faces), [(pose, score)])
    return 0


if __name__ == "__main__":
    sys.exit(main())
