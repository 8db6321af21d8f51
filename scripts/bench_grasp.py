"""Cost of the Ferrari-Canny epsilon (warp_touch.grasp) against the number of contacts.

Random grasps of a 4 cm sphere (seeded), 8-edge cones, mu = 0.5, three kinds: contacts all around
(normals uniform on the sphere), contacts on one side (normals within 60 degrees of +z: every
edge force points down, so no force closure, and a coordinate plane separates the wrenches), and
the same cap tilted (its axis along (1, 1, 1): still no force closure, but no coordinate plane
separates them). Per kind and contact count: median milliseconds per grasp of ``grasp_epsilon``
over a batch of worlds, the share in force closure, the hull's facet count, and, on the same
wrenches in the same run, Qhull alone with its default facet merging and with the joggled input
``grasp`` uses, and the interior test's linear programme alone (``origin_in_relative_interior``;
the hull and the programme are skipped for flat wrench sets).

    .venv/bin/python scripts/bench_grasp.py [--worlds 16] [--contacts 2,4,8,12,16,24]
"""

import argparse
import time

import numpy as np
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from warp_touch import grasp


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--worlds", type=int, default=16, help="grasps per contact count")
    parser.add_argument("--contacts", default="2,4,8,12,16,24", help="comma-separated contacts per grasp")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    print("kind        contacts  ms/grasp  force-closure  facets  ms Qhull default  ms Qhull QJ  ms LP")
    tilt = Rotation.align_vectors([[1.0, 1.0, 1.0]], [[0.0, 0.0, 1.0]])[0].as_matrix()
    kinds = ("all around", "one side", "tilted")
    for kind, k in ((kind, int(c)) for kind in kinds for c in args.contacts.split(",")):
        normals = rng.normal(size=(args.worlds * k, 3))
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        if kind != "all around":
            normals[:, 2] = np.abs(normals[:, 2])
            while (low := normals[:, 2] < 0.5).any():   # rejection-sample the cap n_z >= cos 60
                redo = rng.normal(size=(low.sum(), 3))
                normals[low] = redo / np.linalg.norm(redo, axis=1, keepdims=True)
            if kind == "tilted":
                normals = normals @ tilt.T
        points = 0.04 * normals
        world = np.repeat(np.arange(args.worlds), k)
        start = time.perf_counter()
        eps = grasp.grasp_epsilon(points, normals, np.zeros(3), 0.04, world, args.worlds)
        per_grasp = (time.perf_counter() - start) / args.worlds * 1e3
        wrenches = grasp.contact_wrenches(points, normals, np.zeros(3), 0.04).reshape(args.worlds, -1, 6)
        default, joggled, facets, lp = [], [], [], []
        for w in wrenches:
            if np.linalg.matrix_rank(w - w.mean(axis=0)) < 6:   # flat: grasp returns 0 without Qhull
                continue
            start = time.perf_counter()
            ConvexHull(w)
            default.append(time.perf_counter() - start)
            start = time.perf_counter()
            facets.append(len(ConvexHull(w, qhull_options="QJ").equations))
            joggled.append(time.perf_counter() - start)
            start = time.perf_counter()
            grasp.origin_in_relative_interior(w)
            lp.append(time.perf_counter() - start)
        ms_default = np.median(default) * 1e3 if default else 0.0
        ms_joggled = np.median(joggled) * 1e3 if joggled else 0.0
        ms_lp = np.median(lp) * 1e3 if lp else 0.0
        print(f"{kind:10s}  {k:8d}  {per_grasp:8.2f}  {np.mean(eps > 0):13.2f}  {np.median(facets) if facets else 0:6.0f}"
              f"  {ms_default:15.2f}  {ms_joggled:11.2f}  {ms_lp:5.2f}")


if __name__ == "__main__":
    main()
