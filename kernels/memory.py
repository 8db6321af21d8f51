"""Per-world contact memory: the contact buffers and the voxel table behind the local contact
memory observation M and the per-finger visit counts N(f, T) of the curiosity bonus.

Both are ``wp.struct``s of world-major arrays with a fixed capacity per world; one thread owns
one world, so nothing needs atomics.

- ``ContactBuffer``, capacity C per world: ``point`` (W, C) vec3 world frame [m], ``normal``
  (W, C) vec3 unit (estimated outward normal of the object surface), ``step`` (W, C) int32,
  ``finger`` (W, C) int32 (0 thumb .. 4 little), ``region`` (W, C) int32 (0 tip, 1 bottom,
  2 left, 3 right), ``count`` (W,) int32. Contacts past the capacity are dropped and counted in
  ``dropped`` (W,) int32.
- ``VoxelMemory``, open addressing with linear probing, H slots per world (H a power of two):
  ``key`` (W, H) int64 (-1 = empty; packs the voxel's integer coordinates relative to the
  world's voxel origin), ``sum`` (W, H) vec3 (sum of contact points [m]), ``count`` (W, H) int32
  (contacts in the voxel), ``visits`` (W, H * 5) int32 (per-finger visits, finger-minor),
  ``slots`` (W, H) int32 (occupied slots in insertion order), ``used`` (W,) int32. The table
  accepts new voxels up to 3/4 of H.
"""

import warp as wp

NUM_FINGERS = wp.constant(5)
_KEY_BITS = wp.constant(wp.int64(21))
_KEY_MASK = wp.constant(wp.int64((1 << 21) - 1))


@wp.struct
class ContactBuffer:
    point: wp.array2d(dtype=wp.vec3)
    normal: wp.array2d(dtype=wp.vec3)
    step: wp.array2d(dtype=wp.int32)
    finger: wp.array2d(dtype=wp.int32)
    region: wp.array2d(dtype=wp.int32)
    count: wp.array(dtype=wp.int32)
    dropped: wp.array(dtype=wp.int32)


@wp.struct
class VoxelMemory:
    key: wp.array2d(dtype=wp.int64)
    sum: wp.array2d(dtype=wp.vec3)
    count: wp.array2d(dtype=wp.int32)
    visits: wp.array2d(dtype=wp.int32)
    slots: wp.array2d(dtype=wp.int32)
    used: wp.array(dtype=wp.int32)


@wp.func
def contact_append(w: int, buf: ContactBuffer, p: wp.vec3, n: wp.vec3, step: int, finger: int, region: int):
    """Append one contact to world ``w``'s buffer (or count it as dropped when full)."""
    c = buf.count[w]
    if c < buf.point.shape[1]:
        buf.point[w, c] = p
        buf.normal[w, c] = n
        buf.step[w, c] = step
        buf.finger[w, c] = finger
        buf.region[w, c] = region
        buf.count[w] = c + 1
    else:
        buf.dropped[w] = buf.dropped[w] + 1


@wp.func
def contact_clear(w: int, buf: ContactBuffer):
    """Empty world ``w``'s contact buffer."""
    buf.count[w] = 0
    buf.dropped[w] = 0


@wp.func
def voxel_key(p: wp.vec3, origin: wp.vec3, voxel_size: float) -> wp.int64:
    """Key of the voxel holding ``p`` [m]: integer coordinates (each 21 bits) relative to ``origin``."""
    q = (p - origin) / voxel_size
    ix = wp.int64(wp.floor(q[0])) & _KEY_MASK
    iy = wp.int64(wp.floor(q[1])) & _KEY_MASK
    iz = wp.int64(wp.floor(q[2])) & _KEY_MASK
    return ix | (iy << _KEY_BITS) | (iz << (_KEY_BITS + _KEY_BITS))


@wp.func
def voxel_insert(w: int, mem: VoxelMemory, p: wp.vec3, finger: int, origin: wp.vec3, voxel_size: float) -> int:
    """Add contact ``p`` of ``finger`` to world ``w``'s voxel table.

    Returns the finger's visit count of that voxel after this visit (1 on a first visit), or 0
    when the table is full and the voxel is new.
    """
    capacity = mem.key.shape[1]
    key = voxel_key(p, origin, voxel_size)
    h = int((key * wp.int64(2654435761)) & wp.int64(capacity - 1))
    for _probe in range(capacity):
        k = mem.key[w, h]
        if k == key:
            mem.sum[w, h] = mem.sum[w, h] + p
            mem.count[w, h] = mem.count[w, h] + 1
            n = mem.visits[w, h * NUM_FINGERS + finger] + 1
            mem.visits[w, h * NUM_FINGERS + finger] = n
            return n
        if k == wp.int64(-1):
            used = mem.used[w]
            if used * 4 >= capacity * 3:
                return 0
            mem.key[w, h] = key
            mem.sum[w, h] = p
            mem.count[w, h] = 1
            mem.visits[w, h * NUM_FINGERS + finger] = 1
            mem.slots[w, used] = h
            mem.used[w] = used + 1
            return 1
        h = (h + 1) & (capacity - 1)
    return 0


@wp.func
def voxel_clear(w: int, mem: VoxelMemory):
    """Empty world ``w``'s voxel table (touches only the occupied slots)."""
    for i in range(mem.used[w]):
        h = mem.slots[w, i]
        mem.key[w, h] = wp.int64(-1)
        mem.sum[w, h] = wp.vec3(0.0)
        mem.count[w, h] = 0
        for f in range(NUM_FINGERS):
            mem.visits[w, h * NUM_FINGERS + f] = 0
    mem.used[w] = 0


@wp.func
def local_contact_memory(w: int, mem: VoxelMemory, center: wp.vec3, direction: wp.vec3, radius: float) -> float:
    """The paper's local contact memory along one action direction.

    M^a = sum_k (p_k . d^a) * [p_k . d^a > 0] over the voxel centroids p_k (relative to
    ``center`` [m]) that lie within ``radius`` [m] of it; ``direction`` is a unit world vector.
    Units: metres.
    """
    m = float(0.0)
    for i in range(mem.used[w]):
        h = mem.slots[w, i]
        rel = mem.sum[w, h] / float(mem.count[w, h]) - center
        if wp.length(rel) < radius:
            proj = wp.dot(rel, direction)
            if proj > 0.0:
                m += proj
    return m
