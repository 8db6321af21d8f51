"""Grasp stability against closed-form cases and two references independent of the hull facets:

- the polar construction: the hull of the wrenches W contains the origin-centred ball of radius r
  exactly when every vertex of the polar polytope {u : w . u <= 1 for all w in W} lies within
  1 / r of the origin, so epsilon = 1 / (the largest vertex norm); its vertices come from SciPy's
  halfspace intersection (the dual problem, not the hull's facet equations), and the farthest
  one is checked as a witness: no wrench reaches beyond 1 / its norm along its direction;
- linear programs (HiGHS): how far the hull reaches from the origin along a wrench direction,
  and whether a wrench lies in the cone the contacts can apply at all.
"""

import numpy as np
import pytest
from scipy.optimize import linprog
from scipy.spatial import HalfspaceIntersection
from scipy.spatial.transform import Rotation

from warp_touch import grasp
from warp_touch.errors import InputError

BOX_HALF = 0.03   # half width of the pinched box along x, metres
RADIUS = 0.05     # torque scale, metres


def _wrenches(points, normals, mu, radius=RADIUS, center=(0.0, 0.0, 0.0)):
    return grasp.contact_wrenches(points, normals, np.asarray(center), radius, mu).reshape(-1, 6)


def _epsilon(points, normals, mu, radius=RADIUS, center=(0.0, 0.0, 0.0)):
    return float(grasp.grasp_epsilon(points, normals, np.asarray(center), radius, mu=mu)[0])


def _polar_epsilon(w):
    """1 / the largest vertex norm of {u : w . u <= 1}; needs the origin strictly inside the hull of w."""
    halfspaces = np.hstack([w, -np.ones((len(w), 1))])
    vertices = HalfspaceIntersection(halfspaces, np.zeros(6)).intersections
    far = vertices[np.argmax(np.linalg.norm(vertices, axis=1))]
    # the witness: along far's direction no wrench reaches beyond 1 / |far|, so no larger ball fits
    assert (w @ far).max() == pytest.approx(1.0, rel=1e-9)
    return 1.0 / np.linalg.norm(far)


def _reach(w, u):
    """Largest t with t * u in the convex hull of the wrenches w (an LP over convex weights)."""
    m = len(w)
    cost = np.zeros(m + 1)
    cost[-1] = -1.0
    a_eq = np.zeros((7, m + 1))
    a_eq[:6, :m] = w.T
    a_eq[:6, -1] = -u
    a_eq[6, :m] = 1.0
    b_eq = np.zeros(7)
    b_eq[6] = 1.0
    res = linprog(cost, A_eq=a_eq, b_eq=b_eq, bounds=[(0, None)] * m + [(None, None)], method="highs")
    assert res.status == 0
    return res.x[-1]


def _can_apply(w, g):
    """Whether the wrench g is a non-negative combination of the edge wrenches w (an LP feasibility test)."""
    res = linprog(np.zeros(len(w)), A_eq=w.T, b_eq=g, bounds=[(0, None)] * len(w), method="highs")
    return res.status == 0


def _check_against_references(w, epsilon, seed=0):
    assert epsilon == pytest.approx(_polar_epsilon(w), rel=1e-7)
    # the ball lies in the hull: the hull reaches at least epsilon along every sampled direction
    rng = np.random.default_rng(seed)
    directions = rng.normal(size=(100, 6))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    reach = np.array([_reach(w, u) for u in np.vstack([directions, np.eye(6), -np.eye(6)])])
    assert reach.min() >= epsilon - 1e-7


def _pinch(normals_x=(1.0, -1.0), d=0.02):
    """Two pads per side pinching the box's x faces: contacts at (+-BOX_HALF, +-d, 0)."""
    points, normals = [], []
    for sx in normals_x:
        for sy in (1.0, -1.0):
            points.append((sx * BOX_HALF, sy * d, 0.0))
            normals.append((sx, 0.0, 0.0))
    return np.array(points), np.array(normals)


def test_cone_edges_lie_on_the_cone_with_unit_normal_force():
    rng = np.random.default_rng(1)
    n = rng.normal(size=(50, 3))
    n[0] = (0.0, 0.0, 1.0)   # both branches of the tangent basis
    n[1] = (0.0, 0.0, -3.0)  # a normal that is not unit length
    unit = n / np.linalg.norm(n, axis=1, keepdims=True)
    f = grasp.friction_cone_edges(n, mu=0.7, edges=8)
    assert f.shape == (50, 8, 3)
    normal_part = np.einsum("nej,nj->ne", f, -unit)
    np.testing.assert_allclose(normal_part, 1.0, atol=1e-12)
    tangent = f + unit[:, None, :]
    np.testing.assert_allclose(np.linalg.norm(tangent, axis=2), 0.7, atol=1e-12)
    np.testing.assert_allclose(tangent.mean(axis=1), 0.0, atol=1e-12)
    # evenly spaced: consecutive edges 45 degrees apart around the normal
    cos = np.einsum("nej,nej->ne", tangent, np.roll(tangent, 1, axis=1)) / 0.49
    np.testing.assert_allclose(cos, np.cos(np.pi / 4), atol=1e-12)


def test_contact_wrenches_are_force_and_scaled_torque():
    rng = np.random.default_rng(2)
    p = rng.normal(size=(6, 3)) * 0.05
    n = rng.normal(size=(6, 3))
    center = rng.normal(size=(6, 3)) * 0.01
    radius = rng.uniform(0.02, 0.1, size=6)
    w = grasp.contact_wrenches(p, n, center, radius, mu=0.4)
    f = grasp.friction_cone_edges(n, mu=0.4)
    assert w.shape == (6, 8, 6)
    np.testing.assert_array_equal(w[..., :3], f)
    for i in range(6):
        for e in range(8):
            np.testing.assert_allclose(w[i, e, 3:], np.cross(p[i] - center[i], f[i, e]) / radius[i], atol=1e-12)


def test_antipodal_box_pinch_with_friction_is_force_closure():
    points, normals = _pinch()
    eps = _epsilon(points, normals, mu=0.5)
    assert eps > 0.05 and grasp.force_closure(eps)
    # by hand: every edge's tangential force along the direction half-way between two edges is
    # at most mu cos(pi / 8) per unit normal force, so no ball larger than that fits in the hull
    assert eps <= 0.5 * np.cos(np.pi / 8) + 1e-12
    _check_against_references(_wrenches(points, normals, 0.5), eps)


def test_antipodal_pinch_without_enough_friction_is_not_force_closure():
    points, normals = _pinch()
    # frictionless pads: the forces are all along x, nothing resists a push along y
    w = _wrenches(points, normals, 0.0)
    assert not _can_apply(w, np.array([0.0, 1.0, 0.0, 0.0, 0.0, 0.0]))
    assert _epsilon(points, normals, mu=0.0) == 0.0
    # two antipodal point contacts (one pad a side) never resist torsion about the line through
    # them, whatever the friction: every wrench has zero torque about x
    for mu in (0.5, 2.0, 10.0):
        w = _wrenches(points[[0, 2]] * [1.0, 0.0, 1.0], normals[[0, 2]], mu)
        np.testing.assert_allclose(w[:, 3], 0.0, atol=1e-15)
        assert not _can_apply(w, np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0]))
        assert _epsilon(points[[0, 2]] * [1.0, 0.0, 1.0], normals[[0, 2]], mu=mu) == 0.0


def test_tilted_pinch_needs_friction_above_the_tilt():
    # the pinched faces lean in by alpha (outward normals (+-cos a, 0, sin a)): the squeeze pushes
    # the object up, and friction holds it only when mu > tan(alpha)
    alpha = 0.3
    points, _ = _pinch()
    normals = np.array([(np.sign(p[0]) * np.cos(alpha), 0.0, np.sin(alpha)) for p in points])
    low = 0.9 * np.tan(alpha)
    w = _wrenches(points, normals, low)
    # by hand: f_z = -sin(alpha) + (tangential part, at most mu cos(alpha)) < 0 for every edge
    assert w[:, 2].max() <= -np.sin(alpha) + low * np.cos(alpha) + 1e-12 < 0.0
    assert not _can_apply(w, np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0]))
    assert _epsilon(points, normals, mu=low) == 0.0
    # the linearised cone contains the true cone of mu cos(pi / 8): above the tilt with margin
    high = 1.5 * np.tan(alpha) / np.cos(np.pi / 8)
    eps = _epsilon(points, normals, mu=high)
    assert eps > 0.0
    _check_against_references(_wrenches(points, normals, high), eps, seed=1)


def test_a_single_contact_is_never_force_closure():
    rng = np.random.default_rng(3)
    for _ in range(20):
        n = rng.normal(size=(1, 3))
        p = rng.normal(size=(1, 3)) * 0.05
        mu = rng.uniform(0.0, 10.0)
        assert _epsilon(p, n, mu=mu) == 0.0
        # by hand: every edge pushes against the normal, so nothing pulls along it
        w = _wrenches(p, n, mu)
        g = np.concatenate([n[0] / np.linalg.norm(n[0]), np.zeros(3)])
        assert not _can_apply(w, g)


def test_coplanar_contacts_cannot_resist_the_out_of_plane_wrench():
    rng = np.random.default_rng(4)
    # many fingers on the top face of a box (plane z = h, normals +z), rough contacts: every
    # force has f_z = -1, so nothing holds the object down against a lift
    xy = rng.uniform(-0.04, 0.04, size=(12, 2))
    points = np.column_stack([xy, np.full(12, 0.02)])
    normals = np.tile([0.0, 0.0, 1.0], (12, 1))
    w = _wrenches(points, normals, 1.0)
    np.testing.assert_allclose(w[:, 2], -1.0, atol=1e-15)
    assert not _can_apply(w, np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0]))
    assert _epsilon(points, normals, mu=1.0) == 0.0
    # frictionless fingers around a disc in the plane z = 0 with in-plane normals: no force along
    # z and no torque about x or y, whatever the number of contacts
    angle = np.sort(rng.uniform(0.0, 2.0 * np.pi, size=10))
    normals = np.column_stack([np.cos(angle), np.sin(angle), np.zeros(10)])
    w = _wrenches(normals * 0.04, normals, 0.0)
    np.testing.assert_allclose(w[:, [2, 3, 4]], 0.0, atol=1e-15)
    assert not _can_apply(w, np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0]))
    assert _epsilon(normals * 0.04, normals, mu=0.0) == 0.0


@pytest.mark.parametrize("fingers", [3, 4])
def test_three_and_four_finger_sphere_grasps_are_force_closure(fingers):
    r = 0.04
    if fingers == 3:   # equatorial, 120 degrees apart
        angle = 2.0 * np.pi * np.arange(3) / 3
        normals = np.column_stack([np.cos(angle), np.sin(angle), np.zeros(3)])
    else:              # the corners of a tetrahedron
        normals = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]]) / np.sqrt(3.0)
    eps = _epsilon(normals * r, normals, mu=0.5, radius=r)
    assert eps > 0.0
    _check_against_references(_wrenches(normals * r, normals, 0.5, radius=r), eps, seed=fingers)
    # frictionless contacts on a sphere push through its centre and resist no torque
    assert _epsilon(normals * r, normals, mu=0.0, radius=r) == 0.0


def _random_grasp(rng, contacts=5):
    normals = rng.normal(size=(contacts, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return normals * rng.uniform(0.03, 0.05, size=(contacts, 1)), normals


def test_translating_the_grasp_and_centre_leaves_epsilon_unchanged():
    rng = np.random.default_rng(5)
    p, n = _random_grasp(rng)
    shift = np.array([0.3, -0.2, 0.5])
    eps = _epsilon(p, n, mu=0.5)
    assert eps > 0.0
    assert _epsilon(p + shift, n, mu=0.5, center=shift) == pytest.approx(eps, rel=1e-9)


def test_rotating_the_grasp_keeps_epsilon_within_the_linearisation():
    # the cone edges' tangent basis follows a fixed axis, so a rotated grasp has its cones turned
    # about their normals; the 8-edge cone of mu lies between the true cones of mu cos(pi / 8)
    # and mu, so each grasp with mu bounds the other with mu cos(pi / 8) from above
    rng = np.random.default_rng(6)
    shrink = np.cos(np.pi / 8)
    for k in range(5):
        p, n = _random_grasp(rng, contacts=4 + k % 2)
        rot = Rotation.random(random_state=k).as_matrix()
        pr, nr = p @ rot.T, n @ rot.T
        eps, eps_rot = _epsilon(p, n, 0.6), _epsilon(pr, nr, 0.6)
        assert eps_rot >= _epsilon(p, n, 0.6 * shrink) - 1e-12
        assert eps >= _epsilon(pr, nr, 0.6 * shrink) - 1e-12
        assert eps_rot == pytest.approx(eps, rel=0.25)
    # a quarter turn about z maps the tangent basis of normals off the z axis onto itself
    p, n = _random_grasp(np.random.default_rng(7))
    n[:, 2] = np.clip(n[:, 2], -0.5, 0.5)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    quarter = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    assert _epsilon(p @ quarter.T, n @ quarter.T, 0.5) == pytest.approx(_epsilon(p, n, 0.5), rel=1e-9)


def test_more_friction_never_lowers_epsilon():
    rng = np.random.default_rng(8)
    for _ in range(4):
        p, n = _random_grasp(rng, contacts=4)
        eps = [_epsilon(p, n, mu) for mu in (0.0, 0.1, 0.3, 0.5, 0.8, 1.2)]
        assert all(b >= a - 1e-12 for a, b in zip(eps, eps[1:]))
        assert eps[0] == 0.0 and eps[-1] > 0.0


def test_batched_worlds_match_one_grasp_at_a_time():
    rng = np.random.default_rng(9)
    grasps = [_random_grasp(rng, contacts=c) for c in (4, 1, 5, 3)]
    centers = rng.normal(size=(5, 3)) * 0.01
    radii = rng.uniform(0.04, 0.06, size=5)
    points = np.vstack([g[0] + centers[w] for w, g in enumerate(grasps)] + [np.zeros((2, 3))])
    normals = np.vstack([g[1] for g in grasps] + [np.ones((2, 3))])
    world = np.concatenate([np.full(len(g[0]), w) for w, g in enumerate(grasps)] + [[-1, -1]])
    order = rng.permutation(len(world))   # contacts of the worlds interleaved, unused slots at -1
    eps = grasp.grasp_epsilon(points[order], normals[order], centers, radii, world[order], mu=0.5)
    assert eps.shape == (5,) and eps.dtype == np.float64
    for w, (p, n) in enumerate(grasps):
        one = grasp.grasp_epsilon(p + centers[w], n, centers[w], radii[w], mu=0.5)[0]
        # the contacts reach Qhull in another order, so its joggle differs (about 1e-11)
        assert eps[w] == pytest.approx(one, rel=1e-9, abs=1e-12)
    again = grasp.grasp_epsilon(points[order], normals[order], centers, radii, world[order], mu=0.5)
    np.testing.assert_array_equal(eps, again)   # the same input gives the same epsilon
    assert eps[1] == 0.0 and eps[4] == 0.0   # a single contact, and a world without contacts
    assert grasp.force_closure(eps).tolist() == (eps > 0.0).tolist()


def test_degenerate_wrench_sets_give_zero_without_a_qhull_error():
    # the same contact seven times over (the wrenches span no more than one contact's)
    p = np.tile([[0.03, 0.0, 0.0]], (7, 1))
    n = np.tile([[1.0, 0.0, 0.0]], (7, 1))
    assert _epsilon(p, n, 0.5) == 0.0
    # six wrenches or fewer span at most a 5-D affine subspace: no ball of 6-D fits
    w6 = np.random.default_rng(10).normal(size=(6, 6))
    assert grasp.wrench_epsilon(w6) == 0.0 and grasp.wrench_epsilon(np.vstack([w6, -w6])) > 0.0
    assert grasp.wrench_epsilon(np.zeros((0, 6))) == 0.0
    # no contacts at all
    assert grasp.grasp_epsilon(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(3), 0.05).tolist() == [0.0]


def test_object_radius_is_the_farthest_vertex():
    v = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, -0.3, 0.4]])
    assert grasp.object_radius(v, np.zeros(3)) == pytest.approx(0.5)
    assert grasp.object_radius(v, np.array([0.0, -0.3, 0.4])) == pytest.approx(np.sqrt(0.26))


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(points=np.zeros((2, 2))), "contact points have shape"),
        (dict(normals=np.zeros((2, 3))), "zero length"),
        (dict(normals=np.ones((3, 3))), "normals of shape"),
        (dict(points=np.full((2, 3), np.nan)), "not finite"),
        (dict(mu=-0.1), "friction coefficient"),
        (dict(edges=2), "edges=2"),
        (dict(radius=0.0), "radius"),
        (dict(center=np.zeros(2)), "center has shape"),
        (dict(world=np.array([0, 3]), num_worlds=2), "world index 3"),
        (dict(world=np.array([0.0, 1.0])), "world has shape"),
    ],
)
def test_bad_input_raises_input_error(kwargs, message):
    args = dict(points=np.array([[0.03, 0.0, 0.0], [-0.03, 0.0, 0.0]]),
                normals=np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]]), center=np.zeros(3), radius=0.05)
    args.update(kwargs)
    with pytest.raises(InputError, match=message):
        grasp.grasp_epsilon(**args)


def test_the_interior_test_agrees_with_the_hull_on_random_grasps():
    """origin_in_relative_interior (an LP) holds exactly where the hull's signed distance is
    positive, so wrench_epsilon, which skips the hull where it fails, is the hull's epsilon."""
    rng = np.random.default_rng(21)
    inside = outside = 0
    for trial in range(60):
        p, n = _random_grasp(rng, contacts=int(rng.integers(2, 7)))
        mu = float(rng.choice([0.2, 0.5, 1.0]))
        w = _wrenches(p, n, mu)
        distance = grasp.wrench_distance(w)
        if abs(distance) < 1e-6:
            continue  # on the boundary within the joggle: either answer is right
        assert grasp.origin_in_relative_interior(w) == (distance > 0.0), trial
        assert grasp.wrench_epsilon(w) == (distance if distance > 0.0 else 0.0)
        inside += distance > 0.0
        outside += distance < 0.0
    assert inside >= 10 and outside >= 10  # both cases were exercised
    # closed-form cases: an antipodal pinch with friction is inside; without friction its
    # wrenches are flat (the origin inside their relative interior, yet no 6-D ball: epsilon 0);
    # pads on one face only push one way: not inside
    p, n = _pinch()
    assert grasp.origin_in_relative_interior(_wrenches(p, n, 0.5))
    assert grasp.origin_in_relative_interior(_wrenches(p, n, 0.0)) and _epsilon(p, n, 0.0) == 0.0
    p, n = _pinch(normals_x=(1.0, 1.0))
    assert not grasp.origin_in_relative_interior(_wrenches(p, n, 0.5))
