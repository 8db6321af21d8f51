"""Grasp stability: Coulomb friction cones, contact wrenches and the Ferrari-Canny epsilon metric.

NumPy, float64, on the host. Conventions (``docs/grasp.md``):

- Contacts are point contacts with Coulomb friction. ``points`` are the contact points and
  ``normals`` the object's **outward** surface normals there (the run file's convention), both
  in the object frame (or any frame, as long as ``center`` is in the same one), metres. The
  hand pushes against the normal: a contact force is ``f = c (-n + t)`` with ``c >= 0`` and a
  tangential part ``|t| <= mu``.
- Each cone is linearised into ``edges`` (8 by default) edge forces ``-n + mu (cos a t1 + sin a t2)``,
  ``a = 2 pi j / edges``, with unit normal component (the polygon's vertices lie on the true
  cone, so the linearised cone lies inside it and contains the cone of ``mu cos(pi / edges)``).
- A contact wrench is ``(f, (p - center) x f / radius)``: torques about the object's centre,
  divided by the object's radius (Ferrari & Canny's torque scale) so that forces and torques
  are commensurate.
- Epsilon (Ferrari & Canny's Q1, normal forces summing to at most one) is the radius of the
  largest origin-centred ball inside the convex hull of all edge wrenches of the grasp: the
  smallest distance from the origin to a facet of the hull (SciPy's Qhull). It is 0 when the
  origin is not strictly inside the hull, when there are fewer than 7 wrenches or when the
  wrenches do not span the 6-D wrench space (a flat hull): no Qhull error escapes.
- Force closure: epsilon > 0 (``force_closure``).
- The signed distance (``wrench_distance``, ``grasp_distance``): the origin's distance to the
  hull's nearest facet plane, negative outside; epsilon is its positive part. It ranks grasps
  that are not yet force closure (the holder's expert). ``wrench_weakest`` / ``grasp_weakest``
  also return the outward unit normal of that facet: the wrench direction the grasp resists
  least (the holder's observation).

Batched over grasps by a world index per contact (``grasp_epsilon``): the wrenches of all
contacts are formed in one vectorised pass, then Qhull runs once per world (a Python loop; one
Qhull call per grasp is the cost, ``docs/grasp.md`` has the measured figure).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import ConvexHull

from warp_touch.errors import InputError

DEFAULT_FRICTION = 0.5
"""Coulomb friction coefficient mu of the contacts (dimensionless)."""

CONE_EDGES = 8
"""Number of edges of the linearised friction cone."""

HULL_TOLERANCE = 1e-9
"""Hull facets closer than this to the origin count as through it (wrench units, forces of order one)."""


def object_radius(vertices, center) -> float:
    """Torque scale of Ferrari & Canny: the largest distance from ``center`` (3,) to a vertex (V, 3), metres."""
    v = np.asarray(vertices, dtype=np.float64)
    c = np.asarray(center, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0 or c.shape != (3,):
        raise InputError(
            f"vertices have shape {v.shape} and center {c.shape}; pass vertices (V, 3) with V > 0 and a center (3,)"
        )
    return float(np.linalg.norm(v - c, axis=1).max())


def friction_cone_edges(normals, mu: float = DEFAULT_FRICTION, edges: int = CONE_EDGES) -> np.ndarray:
    """Edge forces of the linearised Coulomb friction cones.

    Args:
        normals: (N, 3) outward object surface normals at the contacts (normalised here).
        mu: friction coefficient, >= 0.
        edges: number of cone edges, >= 3.

    Returns:
        (N, edges, 3) float64 edge forces on the object, each with unit normal component
        (``-n`` plus a tangential part of length ``mu``).
    """
    n = _unit_normals(normals)
    mu, edges = _check_cone(mu, edges)
    # a tangent basis per normal: the helper axis is z unless the normal is close to it
    helper = np.where(np.abs(n[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    t1 = np.cross(n, helper)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(n, t1)
    angle = 2.0 * np.pi * np.arange(edges) / edges
    tangent = np.cos(angle)[None, :, None] * t1[:, None, :] + np.sin(angle)[None, :, None] * t2[:, None, :]
    return -n[:, None, :] + mu * tangent


def contact_wrenches(
    points, normals, center, radius, mu: float = DEFAULT_FRICTION, edges: int = CONE_EDGES
) -> np.ndarray:
    """Wrenches of the friction cone edges of point contacts.

    Args:
        points: (N, 3) contact points, metres.
        normals: (N, 3) outward object surface normals at the contacts.
        center: (3,) torque reference (the object's centre), or (N, 3) one per contact, metres.
        radius: torque scale (the object's radius) > 0, metres: scalar or (N,) one per contact.
        mu: friction coefficient, >= 0.
        edges: number of cone edges, >= 3.

    Returns:
        (N, edges, 6) float64 wrenches ``(fx, fy, fz, tx / radius, ty / radius, tz / radius)``.
    """
    p = _points(points)
    f = friction_cone_edges(normals, mu, edges)
    if len(f) != len(p):
        raise InputError(f"{len(p)} contact points but {len(f)} normals; pass one normal per point")
    c = np.asarray(center, dtype=np.float64)
    if c.shape not in ((3,), (len(p), 3)) or not np.all(np.isfinite(c)):
        raise InputError(f"center has shape {c.shape}; pass a finite (3,) centre or one (N, 3) per contact")
    r = np.asarray(radius, dtype=np.float64)
    if r.shape not in ((), (len(p),)) or not np.all(r > 0.0) or not np.all(np.isfinite(r)):
        raise InputError(
            f"radius {radius!r} is not a positive finite scalar or (N,) array; pass the object's radius in metres"
        )
    arm = (p - c) / (r[..., None] if r.ndim else r)
    torque = np.cross(arm[:, None, :], f)
    return np.concatenate([f, torque], axis=2)


def wrench_distance(wrenches) -> float:
    """Signed Ferrari-Canny distance of a set of wrenches: the origin's distance to the nearest
    facet plane of their convex hull, positive when the origin lies inside the hull (then it is
    epsilon), negative outside (minus its distance beyond the facet plane it is farthest beyond),
    0 on the boundary. The holder's expert ranks grasps that are not yet force closure by it.

    A hull that does not span 6-D (fewer than 7 wrenches, or the smallest singular value of the
    centred wrenches below ``HULL_TOLERANCE`` of the largest) is flat: a facet plane runs through
    its affine span, so the distance is minus the larger of the origin's distance to that span
    and its signed distance beyond the hull within the span (never positive: a flat hull holds no
    ball). One wrench: minus its norm.

    Args:
        wrenches: (M, 6) wrenches (``contact_wrenches`` reshaped to (N * edges, 6)), M >= 1.

    Returns:
        the signed distance (wrench units); ``-inf`` for no wrenches.
    """
    return wrench_weakest(wrenches)[0]


def wrench_weakest(wrenches) -> tuple[float, np.ndarray]:
    """The signed distance of :func:`wrench_distance` and the wrench direction the set resists
    least: the outward unit normal (6,) of the hull facet that gives the distance (the facet
    nearest the origin when the origin is inside; the one it lies farthest beyond when outside),
    so the hull's support in that direction is the distance. Zeros (6,) where the hull does not
    span 6-D (a flat hull: no facet of the 6-D hull exists) or there are no wrenches.

    Args:
        wrenches: (M, 6) wrenches, as :func:`wrench_distance`.

    Returns:
        (distance, direction (6,) float64).
    """
    w = _wrenches(wrenches)
    if len(w) == 0:
        return -np.inf, np.zeros(6)
    mean = w.mean(axis=0)
    _, s, vt = np.linalg.svd(w - mean, full_matrices=False)
    rank = int((s > HULL_TOLERANCE * max(1.0, s[0])).sum())
    if rank == 6:
        eq = _facets(w)
        k = int(np.argmax(eq[:, 6]))  # a . 0 + b of every facet: the origin's excess
        return -float(eq[k, 6]), eq[k, :6].copy()
    basis = vt[:rank]  # (rank, 6) orthonormal basis of the hull's affine span
    origin = -mean @ basis.T  # the origin's projection, span coordinates
    off = float(np.linalg.norm(-mean - origin @ basis))  # the origin's distance to the span
    coords = (w - mean) @ basis.T
    if rank == 0:
        beyond = -np.inf
    elif rank == 1:
        beyond = float(max(coords[:, 0].min() - origin[0], origin[0] - coords[:, 0].max()))
    else:
        eq = _facets(coords)
        beyond = float((eq[:, :-1] @ origin + eq[:, -1]).max())
    return -max(off, beyond), np.zeros(6)


def _facets(points: np.ndarray) -> np.ndarray:
    """(F, D + 1) facet equations (a, b) of the convex hull of ``points`` (M, D) that span D-D:
    a . x + b <= 0 inside, a a unit outward normal. Joggled input (perturbed by about 1e-11 of
    the points' size): simplicial facets, no precision errors on the many coplanar edge
    wrenches, faster than Qhull's facet merging."""
    return ConvexHull(points, qhull_options="QJ").equations


def wrench_epsilon(wrenches) -> float:
    """Ferrari-Canny epsilon of a set of wrenches: the largest origin-centred ball in their convex
    hull, the positive part of :func:`wrench_distance`.

    Args:
        wrenches: (M, 6) wrenches (``contact_wrenches`` reshaped to (N * edges, 6)).

    Returns:
        epsilon >= 0 (0 when the origin is not strictly inside the hull, for fewer than 7
        wrenches and for wrenches that do not span 6-D).
    """
    w = _wrenches(wrenches)
    if len(w) < 7:
        return 0.0
    # all wrenches on one side of a coordinate plane: the origin is not strictly inside the hull
    # (a cheap first test, the common case of contacts that all push one way)
    if (w.max(axis=0) <= HULL_TOLERANCE).any() or (w.min(axis=0) >= -HULL_TOLERANCE).any():
        return 0.0
    distance = wrench_distance(w)
    return distance if distance > HULL_TOLERANCE else 0.0


def grasp_epsilon(points, normals, center, radius, world=None, num_worlds: int | None = None,
                  mu: float = DEFAULT_FRICTION, edges: int = CONE_EDGES) -> np.ndarray:
    """Ferrari-Canny epsilon of one grasp per world from the contacts of all worlds.

    Args:
        points: (N, 3) contact points of all worlds, metres.
        normals: (N, 3) outward object surface normals at the contacts.
        center: (3,) object centre shared by all worlds, or (W, 3) one per world, metres.
        radius: object radius (torque scale) > 0, metres: scalar or (W,) one per world.
        world: (N,) int world index of each contact in [0, W); a negative index drops the
            contact (an unused buffer slot). ``None``: all contacts form one grasp (W = 1,
            ``num_worlds`` ignored).
        num_worlds: W; defaults to ``world.max() + 1`` (or the leading size of a per-world
            ``center`` / ``radius``).
        mu: friction coefficient, >= 0.
        edges: number of cone edges, >= 3.

    Returns:
        (W,) float64 epsilon per world (0 for a world without force closure, or without contacts).
    """
    return _per_world(wrench_epsilon, 0.0, points, normals, center, radius, world, num_worlds, mu, edges)


def grasp_distance(points, normals, center, radius, world=None, num_worlds: int | None = None,
                   mu: float = DEFAULT_FRICTION, edges: int = CONE_EDGES) -> np.ndarray:
    """Signed Ferrari-Canny distance (:func:`wrench_distance`) of one grasp per world, arguments as
    :func:`grasp_epsilon` (whose epsilon is its positive part). Returns (W,) float64, ``-inf``
    for a world without contacts."""
    return _per_world(wrench_distance, -np.inf, points, normals, center, radius, world, num_worlds, mu, edges)


def grasp_weakest(points, normals, center, radius, world=None, num_worlds: int | None = None,
                  mu: float = DEFAULT_FRICTION, edges: int = CONE_EDGES) -> tuple[np.ndarray, np.ndarray]:
    """:func:`wrench_weakest` of one grasp per world, arguments as :func:`grasp_epsilon`. Returns
    the signed distance (W,) float64 (``-inf`` for a world without contacts) and the least-resisted
    wrench direction (W, 6) (force part, then torque part in the units of ``contact_wrenches``;
    zeros for a flat hull or no contacts)."""
    return _per_world(wrench_weakest, (-np.inf, np.zeros(6)), points, normals, center, radius, world, num_worlds, mu, edges)


def _per_world(metric, empty: float, points, normals, center, radius, world, num_worlds, mu, edges) -> np.ndarray:
    """``metric`` of each world's edge wrenches (``grasp_epsilon``'s arguments), ``empty`` for a
    world without contacts; a metric of several values (``empty`` a tuple) gives a tuple of arrays."""
    p = _points(points)
    n = np.asarray(normals, dtype=np.float64)
    if n.shape != p.shape:
        raise InputError(f"{len(p)} contact points but normals of shape {n.shape}; pass one (N, 3) normal per point")
    if world is None:
        world = np.zeros(len(p), dtype=np.int64)
        num_worlds = 1
    world = np.asarray(world)
    if world.shape != (len(p),) or not np.issubdtype(world.dtype, np.integer):
        raise InputError(
            f"world has shape {world.shape} and dtype {world.dtype}; pass one integer world index per contact ({len(p)},)"
        )
    c = np.asarray(center, dtype=np.float64)
    r = np.asarray(radius, dtype=np.float64)
    if num_worlds is None:
        sizes = [len(c)] if c.ndim == 2 else []
        sizes += [len(r)] if r.ndim == 1 else []
        num_worlds = sizes[0] if sizes else int(world.max(initial=-1)) + 1
    if num_worlds < 0 or world.max(initial=-1) >= num_worlds:
        raise InputError(
            f"a contact's world index {int(world.max(initial=-1))} is not below num_worlds={num_worlds}; "
            "pass indices in [0, num_worlds)"
        )
    if c.shape not in ((3,), (num_worlds, 3)):
        raise InputError(f"center has shape {c.shape}; pass (3,) or one (W, 3) per world with W = {num_worlds}")
    if r.shape not in ((), (num_worlds,)):
        raise InputError(f"radius has shape {r.shape}; pass a scalar or one (W,) per world with W = {num_worlds}")
    keep = world >= 0
    idx = world[keep]
    c_rows = c[idx] if c.ndim == 2 else c
    wrenches = contact_wrenches(p[keep], n[keep], c_rows, r[idx] if r.ndim == 1 else r, mu, edges)
    value = [empty] * num_worlds
    order = np.argsort(idx, kind="stable")
    starts = np.searchsorted(idx[order], np.arange(num_worlds + 1))
    for w in range(num_worlds):
        rows = order[starts[w]:starts[w + 1]]
        if len(rows):
            value[w] = metric(wrenches[rows].reshape(-1, 6))
    if isinstance(empty, tuple):
        return tuple(np.array([v[i] for v in value], dtype=np.float64).reshape(num_worlds, *np.shape(e)) for i, e in enumerate(empty))
    return np.array(value, dtype=np.float64).reshape(num_worlds)


def force_closure(epsilon) -> np.ndarray:
    """Force closure per grasp: epsilon > 0. ``epsilon`` scalar or (W,); returns bool of the same shape."""
    return np.asarray(epsilon) > 0.0


def _wrenches(wrenches) -> np.ndarray:
    w = np.asarray(wrenches, dtype=np.float64)
    if w.ndim != 2 or w.shape[1] != 6 or not np.all(np.isfinite(w)):
        raise InputError(f"wrenches have shape {w.shape} or are not finite; pass finite (M, 6) wrenches")
    return w


def _points(points) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or not np.all(np.isfinite(p)):
        raise InputError(f"contact points have shape {p.shape} or are not finite; pass finite (N, 3) points in metres")
    return p


def _unit_normals(normals) -> np.ndarray:
    n = np.asarray(normals, dtype=np.float64)
    if n.ndim != 2 or n.shape[1] != 3 or not np.all(np.isfinite(n)):
        raise InputError(f"contact normals have shape {n.shape} or are not finite; pass finite (N, 3) outward normals")
    length = np.linalg.norm(n, axis=1, keepdims=True)
    if np.any(length < 1e-9):
        raise InputError("a contact normal has zero length; pass unit outward surface normals")
    return n / length


def _check_cone(mu, edges) -> tuple[float, int]:
    if not (np.isfinite(mu) and mu >= 0.0):
        raise InputError(f"friction coefficient mu={mu!r} is not a finite number >= 0; pass e.g. mu=0.5")
    if int(edges) != edges or edges < 3:
        raise InputError(f"edges={edges!r} is not an integer >= 3; pass the number of friction cone edges, e.g. 8")
    return float(mu), int(edges)
