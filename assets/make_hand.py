"""Generate the project's PSYONIC Ability Hand descriptions (large size, right and left).

The kinematic numbers below (joint origins, axes, limits, mimic multiplier, fingertip anchor
and FSR frames) are the measured dimensions of PSYONIC's published URDFs (MIT licence),
written out here as tables; the right reference spells the last FSR's ``rpy`` as ``rrpy``,
we use the orientation the left reference gives it (the thumb-tip sensor's outward axis).
The holding (left) hand gets four palm FSR frames of our own on the palm hull's front face
(``palm_fsrs``). The collision geometry is our own: each link's reference convex hull (STL) is measured with
trimesh and replaced by boxes on a grid of cells in the hull's principal frame (slabs along its
longest axis times layers along its thinnest), each box the extent of the hull's part in its
cell, so that the union of the boxes encloses the hull (``fit_boxes``). The generated files
``ability_hand_right.urdf`` and ``ability_hand_left.urdf`` are committed; rerun this script
only to change the description::

    python assets/make_hand.py --reference ../shared/reference/ability_hand

Units: metres, radians. Frames: the ``base`` link is the wrist frame (+z along the fingers,
+y the palm normal, x lateral); every joint rotates about its frame's +z axis.
"""

import argparse
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

FINGERS = ("thumb", "index", "middle", "ring", "pinky")
FSR_START = {"index": 0, "middle": 6, "ring": 12, "pinky": 18, "thumb": 24}  # reference numbering
MIMIC = 1.05851325
FINGER_Q1_LIMIT = (0.0, 1.74)
FINGER_Q2_LIMIT = (0.0, 1.844)
THUMB_Q1_LIMIT = (-1.74, 0.0)
THUMB_Q2_LIMIT = (0.0, 1.74)
FINGER_Q2_ORIGIN = ((38.472723e-3, 3.257695e-3, 0.0), (0.0, 0.0, 0.766))
FINGER_ANCHOR = (31.5541e-3, -10.44e-3, 0.14e-3)

# FSR frames (xyz, rpy) in link 2, in the reference's order k = 0..5 of each finger.
FSR_LONG_FINGER = (
    ((0.02936, -0.01697, -0.00435), (3.14, 0.0, -0.1848)),
    ((0.02961, -0.01394, 0.0), (-1.5708, 0.0, -0.2316)),
    ((0.02936, -0.01697, 0.00435), (0.0, 0.0, -0.1848036056311012)),
    ((0.01472, -0.01100, -0.00435), (3.14159, 0.0, -0.57092)),
    ((0.01472, -0.01099, 0.00435), (0.0, 0.0, -0.57199)),
    ((0.03704, -0.01785, 0.0), (-2.66907, -1.57080, 0.0)),
)
FSR_PINKY = (
    ((0.02556, -0.01391, -0.00435), (3.14, 0.0, -0.1848)),
    ((0.02517, -0.01110, 0.0), (-1.5708, 0.0, -0.2316)),
    ((0.02556, -0.01391, 0.00435), (0.0, 0.0, -0.1848036056311012)),
    ((0.01310, -0.00943, -0.00435), (3.14159, 0.0, -0.57092)),
    ((0.01310, -0.00943, 0.00435), (0.0, 0.0, -0.57199)),
    ((0.03142, -0.01438, 0.0), (-2.66907, -1.57080, 0.0)),
)
THUMB_FSR_XY_RPY = (
    ((0.04747, 0.01988), (-2.29074, 0.00001, 0.41769)),
    ((0.04721, 0.02124), (-1.30899, 0.00001, 0.41769)),
    ((0.04896, 0.01654), (-0.32726, 0.00001, 0.41769)),
    ((0.03739, 0.01536), (-2.29074, 0.00001, 0.41769)),
    ((0.03888, 0.01200), (-0.32726, 0.00001, 0.41769)),
    ((0.05591, 0.02160), (-1.39339, 0.19354, -0.40280)),
)

# Per side: joint-1 origins of index..pinky, the thumb's two joint origins, the thumb anchor,
# the thumb FSRs' z in thumb_L2, and where each reference hull sits in its link.
SIDES = {
    "right": {
        "q1": {
            "index": ((-0.028, -0.009, 0.096), (1.672, -1.317, -1.790)),
            "middle": ((-0.008, -0.012, 0.099), (1.513, -1.322, -1.558)),
            "ring": ((0.012, -0.010, 0.097), (1.361, -1.315, -1.330)),
            "pinky": ((0.031, -0.007, 0.091), (1.410, -1.315, -1.313)),
        },
        "thumb_q1": ((-24.0476665e-3, 3.78124745e-3, 32.32964923e-3), (-0.01675973, -0.08689062, -2.95079797)),
        "thumb_q2": ((27.8283501e-3, 0.0, 14.7507e-3), (1.832595714594045, 0.0, 0.0)),
        "thumb_anchor": (52.00122724e-3, 28.00869333e-3, 6.98483578e-3),
        "thumb_fsr_z": (-0.001239, 0.006439, 0.01241, -0.001289, 0.01244, 0.00558),
        "hulls": {
            "base": (
                "palm_hull_mir.STL",
                (-24.0476665e-3, 3.78124745e-3, 32.32964923e-3),
                (3.14148426, -0.08848813, -3.14036612),
            ),
            "thumb_L1": ("thumb-F1-MIR-hull.STL", (0.0278284, 0.0, 0.0147507), (1.832596, 0.0, 0.0)),
            "thumb_L2": ("thumb-F2-hull.STL", (0.0651867, 0.0233402, 0.00393483), (-3.141592, 0.0, 0.3438291)),
        },
    },
    "left": {
        "q1": {
            "index": ((0.028, -0.009, 0.096), (1.470, -1.317, -1.352)),
            "middle": ((0.008, -0.012, 0.099), (1.629, -1.322, -1.583)),
            "ring": ((-0.012, -0.010, 0.097), (1.780, -1.315, -1.811)),
            "pinky": ((-0.031, -0.007, 0.091), (1.731, -1.315, -1.828)),
        },
        "thumb_q1": ((24.0476665e-3, 3.78124745e-3, 32.32964923e-3), (-3.1250458, -0.08693131, -0.1883423)),
        "thumb_q2": ((27.8283501e-3, 0.0, -14.7507e-3), (4.450589592585541, 0.0, 0.0)),
        "thumb_anchor": (52.0012259e-3, 28.0086971e-3, -0.884835778e-3),
        "thumb_fsr_z": (-0.00874, -0.00106, 0.00491, -0.00879, 0.00494, -0.00192),
        "hulls": {
            "base": (
                "palm_hull.STL",
                (24.0476665e-3, 3.78124745e-3, 32.32964923e-3),
                (3.14148426, 0.08848813, 3.14036612),
            ),
            "thumb_L1": ("thumb-F1-hull.STL", (0.02783, 0.0, -0.01475), (-1.83260, 0.0, 0.0)),
            "thumb_L2": ("thumb-F2-hull.STL", (0.06519, 0.02334, -0.00393), (3.14159, 0.0, 0.34383)),
        },
    },
}
FINGER_HULLS = {
    "L1": ("idx-F1-hull.STL", (0.0384727, 0.0032577, 0.0), (0.0, 0.0, 0.0844739)),
    "L2": ("idx-F2-Lg-hull.STL", (0.0091241, 0.0, 0.0), (0.0, 0.0, 0.0)),
    "pinky_L2": ("idx-F2-hull.STL", (0.0091241, 0.0, 0.0), (0.0, 0.0, 0.0)),
}
# Boxes per link: (slabs along the hull's principal axis, layers along its thinnest axis).
CELLS = {"base": (6, 4), "L1": (5, 3), "L2": (5, 3), "thumb_L1": (4, 3), "thumb_L2": (6, 3)}
# The holding hand's four palm FSRs (links palm_fsr0..3 fixed to the base): on the palm hull's
# front face, the hull facets whose outward normal is within 30 degrees of the palm normal +y.
PALM_FSR_SIDES = ("left",)
PALM_FRONT_COS = float(np.cos(np.radians(30.0)))


def _matrix(xyz, rpy) -> np.ndarray:
    """4x4 transform from a URDF origin (extrinsic roll-pitch-yaw, radians)."""
    m = np.eye(4)
    m[:3, :3] = Rotation.from_euler("xyz", rpy).as_matrix()
    m[:3, 3] = xyz
    return m


def fit_boxes(
    mesh: trimesh.Trimesh, slabs: int, layers: int, step: float = 0.001, seed: int = 0
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Boxes whose union encloses a hull: a grid of cells in the hull's principal frame.

    The hull's convex hull is filled with grid points (``step`` apart); the principal axis is cut
    into ``slabs`` and the thinnest axis into ``layers`` equal parts, and every cell gets the
    bounding box of its inside points grown by half a step.

    Args:
        mesh: the hull in its link frame (metres).
        slabs: cuts along the principal (longest) axis.
        layers: cuts along the thinnest axis.
        step: grid spacing [m].
        seed: seed of the surface samples that define the principal frame.

    Returns:
        list of (centre (3,), rotation (3, 3), half extents (3,)) in the link frame.
    """
    samples, _ = trimesh.sample.sample_surface(mesh, 20000, seed=seed)
    centre = samples.mean(axis=0)
    _, _, vt = np.linalg.svd(samples - centre, full_matrices=False)
    rot = vt.T
    if np.linalg.det(rot) < 0.0:
        rot[:, 2] = -rot[:, 2]
    hull = ConvexHull((mesh.vertices - centre) @ rot)
    lo, hi = hull.points.min(axis=0), hull.points.max(axis=0)
    axes = [np.arange(lo[k] + 0.5 * step, hi[k], step) for k in range(3)]
    grid = np.stack([g.ravel() for g in np.meshgrid(*axes, indexing="ij")], axis=1)
    inside = grid[(grid @ hull.equations[:, :3].T + hull.equations[:, 3] <= 0.0).all(axis=1)]
    cut0 = np.linspace(lo[0], hi[0], slabs + 1)
    cut2 = np.linspace(lo[2], hi[2], layers + 1)
    boxes = []
    for i in range(slabs):
        for k in range(layers):
            in_slab = (inside[:, 0] >= cut0[i]) & (inside[:, 0] <= cut0[i + 1])
            cell = inside[in_slab & (inside[:, 2] >= cut2[k]) & (inside[:, 2] <= cut2[k + 1])]
            if len(cell) == 0:
                continue
            pmin, pmax = cell.min(axis=0) - 0.5 * step, cell.max(axis=0) + 0.5 * step
            boxes.append((centre + rot @ (0.5 * (pmin + pmax)), rot, 0.5 * (pmax - pmin)))
    return boxes


def palm_fsrs(mesh: trimesh.Trimesh) -> list[tuple[np.ndarray, np.ndarray]]:
    """The four palm FSR frames on the palm hull's front face.

    The front face is the hull's facets whose outward normal is within 30 degrees of the palm
    normal (+y); the FSRs sit at the centres of the four quadrants of its extent in x and z
    (order: proximal -x, proximal +x, distal -x, distal +x), on the hull's surface (where a ray
    along -y enters it), with +z the outward normal of the facet there (the convention of the
    fingertip FSRs) and +x the finger direction (+z of the wrist) in the facet's plane.

    Args:
        mesh: the palm hull in the wrist frame (metres).

    Returns:
        list of 4 (xyz (3,), rpy (3,)) in the wrist frame, metres and radians.
    """
    hull = ConvexHull(mesh.vertices)
    a, b = hull.equations[:, :3], hull.equations[:, 3]
    corners = hull.points[np.unique(hull.simplices[a[:, 1] > PALM_FRONT_COS])]
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    facing = a[:, 1] > 1e-9
    frames = []
    for z in (0.75 * lo[2] + 0.25 * hi[2], 0.25 * lo[2] + 0.75 * hi[2]):
        for x in (0.75 * lo[0] + 0.25 * hi[0], 0.25 * lo[0] + 0.75 * hi[0]):
            # the ray's entry point: the lowest y over the facets that face +y (the hull is convex)
            y = (-b[facing] - a[facing, 0] * x - a[facing, 2] * z) / a[facing, 1]
            normal = a[facing][np.argmin(y)]
            along = np.array([0.0, 0.0, 1.0]) - normal[2] * normal
            along /= np.linalg.norm(along)
            rot = np.column_stack([along, np.cross(normal, along), normal])
            frames.append((np.array([x, y.min(), z]), Rotation.from_matrix(rot).as_euler("xyz")))
    return frames


def _fmt(values) -> str:
    return " ".join(f"{v:.8g}" for v in values)


def _origin(xyz, rpy) -> str:
    return f'<origin xyz="{_fmt(xyz)}" rpy="{_fmt(rpy)}"/>'


def _link(name: str, boxes) -> str:
    lines = [f'  <link name="{name}">']
    for i, (centre, rot, half) in enumerate(boxes):
        rpy = Rotation.from_matrix(rot).as_euler("xyz")
        lines += [
            f'    <collision name="{name}_box{i}">',
            f"      {_origin(centre, rpy)}",
            f'      <geometry><box size="{_fmt(2.0 * half)}"/></geometry>',
            "    </collision>",
        ]
    lines.append("  </link>")
    return "\n".join(lines)


def _joint(name, kind, parent, child, xyz, rpy, limit=None, mimic=None) -> str:
    lines = [f'  <joint name="{name}" type="{kind}">', f'    <parent link="{parent}"/>', f'    <child link="{child}"/>']
    lines.append(f"    {_origin(xyz, rpy)}")
    if kind == "revolute":
        lines.append('    <axis xyz="0 0 1"/>')
        lines.append(f'    <limit lower="{limit[0]:.8g}" upper="{limit[1]:.8g}" effort="6.0" velocity="8.0"/>')
    if mimic is not None:
        lines.append(f'    <mimic joint="{mimic}" multiplier="{MIMIC:.9g}" offset="0"/>')
    lines.append("  </joint>")
    return "\n".join(lines)


def hand_urdf(side: str, reference: Path) -> str:
    """The URDF text of one hand, with collision boxes measured from the reference hulls."""
    cfg = SIDES[side]
    models = reference / "models"

    def load(hull):
        filename, xyz, rpy = hull
        mesh = trimesh.load(models / filename)
        mesh.apply_transform(_matrix(xyz, rpy))
        return mesh

    def boxes(hull, cells):
        return fit_boxes(load(hull), *cells)

    parts = [
        '<?xml version="1.0"?>',
        f"<!-- warp-touch PSYONIC Ability Hand, {side}, large. Generated by assets/make_hand.py: kinematics",
        "     from PSYONIC's reference URDF (MIT), collision boxes measured from its hulls. Metres, radians.",
        "     Wrist frame = base: +z along the fingers, +y palm normal, x lateral. -->",
        f'<robot name="ability_hand_{side}">',
        _link("base", boxes(cfg["hulls"]["base"], CELLS["base"])),
    ]
    if side in PALM_FSR_SIDES:
        for k, (xyz, rpy) in enumerate(palm_fsrs(load(cfg["hulls"]["base"]))):
            name = f"palm_fsr{k}"
            parts += [f'  <link name="{name}"/>', _joint(name, "fixed", "base", name, xyz, rpy)]
    for finger in FINGERS:
        if finger == "thumb":
            l1 = boxes(cfg["hulls"]["thumb_L1"], CELLS["thumb_L1"])
            l2 = boxes(cfg["hulls"]["thumb_L2"], CELLS["thumb_L2"])
            j1, j2 = cfg["thumb_q1"], cfg["thumb_q2"]
            limits, mimic = (THUMB_Q1_LIMIT, THUMB_Q2_LIMIT), None
            anchor = cfg["thumb_anchor"]
            fsrs = [((x, y, z), rpy) for ((x, y), rpy), z in zip(THUMB_FSR_XY_RPY, cfg["thumb_fsr_z"])]
        else:
            l1 = boxes(FINGER_HULLS["L1"], CELLS["L1"])
            l2 = boxes(FINGER_HULLS["pinky_L2" if finger == "pinky" else "L2"], CELLS["L2"])
            j1, j2 = cfg["q1"][finger], FINGER_Q2_ORIGIN
            limits, mimic = (FINGER_Q1_LIMIT, FINGER_Q2_LIMIT), f"{finger}_q1"
            anchor = FINGER_ANCHOR
            fsrs = FSR_PINKY if finger == "pinky" else FSR_LONG_FINGER
        parts += [
            _link(f"{finger}_L1", l1),
            _link(f"{finger}_L2", l2),
            _joint(f"{finger}_q1", "revolute", "base", f"{finger}_L1", *j1, limit=limits[0]),
            _joint(f"{finger}_q2", "revolute", f"{finger}_L1", f"{finger}_L2", *j2, limit=limits[1], mimic=mimic),
            f'  <link name="{finger}_anchor"/>',
            _joint(f"{finger}_anchor", "fixed", f"{finger}_L2", f"{finger}_anchor", anchor, (0.0, 0.0, 0.0)),
        ]
        for k, (xyz, rpy) in enumerate(fsrs):
            name = f"fsr{FSR_START[finger] + k}"
            parts += [f'  <link name="{name}"/>', _joint(name, "fixed", f"{finger}_L2", name, xyz, rpy)]
    parts.append("</robot>\n")
    return "\n".join(parts)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--reference", type=Path, required=True, help="folder of PSYONIC's ability_hand URDFs and models/"
    )
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parent, help="output folder")
    args = parser.parse_args()
    for side in SIDES:
        (args.out / f"ability_hand_{side}.urdf").write_text(hand_urdf(side, args.reference))


if __name__ == "__main__":
    main()
