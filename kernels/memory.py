"""Per-world contact memory: the contact buffers and the voxel table behind the local contact
memory observation M and the per-finger visit counts N(f, T) of the curiosity bonus.

Layout (all world-major, fixed capacity per world; one thread owns one world, so no atomics):

- contact buffer, capacity C per world: ``contact_point`` (W, C) vec3 world frame [m],
  ``contact_normal`` (W, C) vec3 unit (estimated outward normal of the object surface),
  ``contact_step`` (W, C) int32, ``contact_finger`` (W, C) int32 (0 thumb .. 4 little),
  ``contact_region`` (W, C) int32 (0 tip, 1 bottom, 2 left, 3 right), ``contact_count`` (W,) int32.
  Contacts past the capacity are dropped and counted in ``contact_dropped`` (W,) int32.
- voxel table, open addressing with linear probing, H slots per world (H a power of two):
  ``voxel_key`` (W, H) int64 (-1 = empty; key packs the voxel's integer coordinates relative to
  the world's ``voxel_origin``), ``voxel_sum`` (W, H) vec3 (sum of contact points [m]),
  ``voxel_count`` (W, H) int32 (contacts in the voxel), ``voxel_visits`` (W, H * 5) int32
  (per-finger visits, finger-minor), ``voxel_list`` (W, H) int32 (occupied slots in insertion
  order), ``voxel_used`` (W,) int32. The table accepts new voxels up to 3/4 of H.
"""

import warp as wp

NUM_FINGERS = wp.constant(5)
_KEY_BITS = wp.constant(wp.int64(21))
_KEY_MASK = wp.constant(wp.int64((1 << 21) - 1))


@wp.func
def voxel_key(p: wp.vec3, origin: wp.vec3, voxel_size: float) -> wp.int64:
    """Key of the voxel holding ``p`` [m]: integer coordinates (each 21 bits) relative to ``origin``."""
    q = (p - origin) / voxel_size
    ix = wp.int64(wp.floor(q[0])) & _KEY_MASK
    iy = wp.int64(wp.floor(q[1])) & _KEY_MASK
    iz = wp.int64(wp.floor(q[2])) & _KEY_MASK
    return ix | (iy << _KEY_BITS) | (iz << (_KEY_BITS + _KEY_BITS))


@wp.func
def voxel_insert(
    w: int,
    p: wp.vec3,
    finger: int,
    origin: wp.vec3,
    voxel_size: float,
    voxel_key_io: wp.array2d(dtype=wp.int64),
    voxel_sum_io: wp.array2d(dtype=wp.vec3),
    voxel_count_io: wp.array2d(dtype=wp.int32),
    voxel_visits_io: wp.array2d(dtype=wp.int32),
    voxel_list_io: wp.array2d(dtype=wp.int32),
    voxel_used_io: wp.array(dtype=wp.int32),
) -> int:
    """Add contact ``p`` of ``finger`` to world ``w``'s voxel table.

    Returns the finger's visit count of that voxel after this visit (1 on a first visit), or 0
    when the table is full and the voxel is new.
    """
    capacity = voxel_key_io.shape[1]
    key = voxel_key(p, origin, voxel_size)
    h = int((key * wp.int64(2654435761)) & wp.int64(capacity - 1))
    for _probe in range(capacity):
        k = voxel_key_io[w, h]
        if k == key:
            voxel_sum_io[w, h] = voxel_sum_io[w, h] + p
            voxel_count_io[w, h] = voxel_count_io[w, h] + 1
            n = voxel_visits_io[w, h * NUM_FINGERS + finger] + 1
            voxel_visits_io[w, h * NUM_FINGERS + finger] = n
            return n
        if k == wp.int64(-1):
            used = voxel_used_io[w]
            if used * 4 >= capacity * 3:
                return 0
            voxel_key_io[w, h] = key
            voxel_sum_io[w, h] = p
            voxel_count_io[w, h] = 1
            voxel_visits_io[w, h * NUM_FINGERS + finger] = 1
            voxel_list_io[w, used] = h
            voxel_used_io[w] = used + 1
            return 1
        h = (h + 1) & (capacity - 1)
    return 0


@wp.func
def voxel_clear(
    w: int,
    voxel_key_io: wp.array2d(dtype=wp.int64),
    voxel_sum_io: wp.array2d(dtype=wp.vec3),
    voxel_count_io: wp.array2d(dtype=wp.int32),
    voxel_visits_io: wp.array2d(dtype=wp.int32),
    voxel_used_io: wp.array(dtype=wp.int32),
    voxel_list_in: wp.array2d(dtype=wp.int32),
):
    """Empty world ``w``'s voxel table (touches only the occupied slots)."""
    for i in range(voxel_used_io[w]):
        h = voxel_list_in[w, i]
        voxel_key_io[w, h] = wp.int64(-1)
        voxel_sum_io[w, h] = wp.vec3(0.0)
        voxel_count_io[w, h] = 0
        for f in range(NUM_FINGERS):
            voxel_visits_io[w, h * NUM_FINGERS + f] = 0
    voxel_used_io[w] = 0


@wp.func
def local_contact_memory(
    w: int,
    wrist_pos: wp.vec3,
    direction: wp.vec3,
    radius: float,
    voxel_sum_in: wp.array2d(dtype=wp.vec3),
    voxel_count_in: wp.array2d(dtype=wp.int32),
    voxel_list_in: wp.array2d(dtype=wp.int32),
    voxel_used_in: wp.array(dtype=wp.int32),
) -> float:
    """The paper's local contact memory along one action direction.

    M^a = sum_k (p_k . d^a) * [p_k . d^a > 0] over the voxel centroids p_k (relative to the wrist
    position [m]) that lie within ``radius`` [m] of the wrist; ``direction`` is a unit world
    vector. Units: metres.
    """
    m = float(0.0)
    for i in range(voxel_used_in[w]):
        h = voxel_list_in[w, i]
        rel = voxel_sum_in[w, h] / float(voxel_count_in[w, h]) - wrist_pos
        if wp.length(rel) < radius:
            proj = wp.dot(rel, direction)
            if proj > 0.0:
                m += proj
    return m
