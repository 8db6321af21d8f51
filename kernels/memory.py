"""Per-world contact memory: the contact buffers and the voxel table behind the local contact
memory observation M and the per-finger visit counts N(f, T) of the curiosity bonus.

Both are ``wp.struct``s of world-major arrays with a fixed capacity per world; one thread owns
one world, so nothing needs atomics.

- ``ContactBuffer``, capacity C per world: ``point`` (W, C) vec3 world frame [m], ``normal``
  (W, C) vec3 unit (estimated outward normal of the object surface), ``step`` (W, C) int32,
  ``finger`` (W, C) int32 (0 thumb .. 4 pinky), ``region`` (W, C) int32 (0 tip, 1 bottom,
  2 left, 3 right), ``on_holder`` (W, C) int32 (1: the sensed surface was the holding hand's, not
  the object's; ground truth for evaluation only), ``count`` (W,) int32. Contacts past the
  capacity are dropped and counted in ``dropped`` (W,) int32.
- ``VoxelMemory``, open addressing with linear probing, H slots per world (H a power of two):
  ``key`` (W, H) int64 (-1 = empty; packs the voxel's integer coordinates relative to the
  world's voxel origin), ``sum`` (W, H) vec3 (sum of contact points [m]), ``count`` (W, H) int32
  (contacts in the voxel), ``visits`` (W, H * 5) int32 (per-finger visits, finger-minor),
  ``slots`` (W, H) int32 (occupied slots in insertion order), ``used`` (W,) int32. The table
  accepts new voxels up to 3/4 of H; contacts in a new voxel past that are left out of the
  memory and counted in ``rejected`` (W,) int32 (their curiosity bonus is 0).

Both counts restart with the world's episode (``contact_clear``, ``voxel_clear``);
``contact_buffer`` and ``voxel_memory`` allocate the structs.
"""

import warp as wp

NUM_FINGERS = wp.constant(5)
_KEY_BITS = wp.constant(wp.int64(21))
_KEY_MASK = wp.constant(wp.int64((1 << 21) - 1))


@wp.struct
class ContactBuffer:
    """The contacts of each world's episode (module docstring)."""

    point: wp.array2d(dtype=wp.vec3)  # (W, C) world frame [m]
    normal: wp.array2d(dtype=wp.vec3)  # (W, C) unit, estimated outward object normal
    step: wp.array2d(dtype=wp.int32)  # (W, C) step of the episode
    finger: wp.array2d(dtype=wp.int32)  # (W, C) 0 thumb .. 4 pinky
    region: wp.array2d(dtype=wp.int32)  # (W, C) 0 tip, 1 bottom, 2 left, 3 right
    on_holder: wp.array2d(dtype=wp.int32)  # (W, C) 1: sensed on the holding hand (ground truth)
    count: wp.array(dtype=wp.int32)  # (W,) contacts kept
    dropped: wp.array(dtype=wp.int32)  # (W,) contacts past the capacity C


@wp.struct
class VoxelMemory:
    """Each world's voxel table of its episode's contacts (module docstring)."""

    key: wp.array2d(dtype=wp.int64)  # (W, H) packed voxel coordinates, -1 empty
    sum: wp.array2d(dtype=wp.vec3)  # (W, H) sum of the voxel's contact points [m]
    count: wp.array2d(dtype=wp.int32)  # (W, H) contacts in the voxel
    visits: wp.array2d(dtype=wp.int32)  # (W, H * 5) per-finger visits, finger-minor
    slots: wp.array2d(dtype=wp.int32)  # (W, H) occupied slots in insertion order
    used: wp.array(dtype=wp.int32)  # (W,) occupied slots
    rejected: wp.array(dtype=wp.int32)  # (W,) contacts in a new voxel turned away by the full table


def contact_buffer(num_worlds: int, capacity: int, device=None) -> ContactBuffer:
    """An empty :class:`ContactBuffer` of ``capacity`` contacts per world."""
    shape = (num_worlds, capacity)
    buf = ContactBuffer()
    buf.point, buf.normal = wp.zeros(shape, dtype=wp.vec3, device=device), wp.zeros(shape, dtype=wp.vec3, device=device)
    buf.step, buf.finger, buf.region, buf.on_holder = (wp.zeros(shape, dtype=wp.int32, device=device) for _ in range(4))
    buf.count, buf.dropped = wp.zeros(num_worlds, dtype=wp.int32, device=device), wp.zeros(num_worlds, dtype=wp.int32, device=device)
    return buf


def voxel_memory(num_worlds: int, capacity: int, device=None) -> VoxelMemory:
    """An empty :class:`VoxelMemory` of ``capacity`` slots per world (a power of two)."""
    shape = (num_worlds, capacity)
    mem = VoxelMemory()
    mem.key = wp.full(shape, -1, dtype=wp.int64, device=device)
    mem.sum = wp.zeros(shape, dtype=wp.vec3, device=device)
    mem.count, mem.slots = wp.zeros(shape, dtype=wp.int32, device=device), wp.zeros(shape, dtype=wp.int32, device=device)
    mem.visits = wp.zeros((num_worlds, capacity * NUM_FINGERS), dtype=wp.int32, device=device)
    mem.used, mem.rejected = wp.zeros(num_worlds, dtype=wp.int32, device=device), wp.zeros(num_worlds, dtype=wp.int32, device=device)
    return mem


@wp.func
def contact_append(w: int, buf: ContactBuffer, p: wp.vec3, n: wp.vec3, step: int, finger: int, region: int, on_holder: int):
    """Append one contact to world ``w``'s buffer (or count it as dropped when full)."""
    c = buf.count[w]
    if c < buf.point.shape[1]:
        buf.point[w, c] = p
        buf.normal[w, c] = n
        buf.step[w, c] = step
        buf.finger[w, c] = finger
        buf.region[w, c] = region
        buf.on_holder[w, c] = on_holder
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
    when the table is full and the voxel is new (counted in ``mem.rejected``).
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
                break
            mem.key[w, h] = key
            mem.sum[w, h] = p
            mem.count[w, h] = 1
            mem.visits[w, h * NUM_FINGERS + finger] = 1
            mem.slots[w, used] = h
            mem.used[w] = used + 1
            return 1
        h = (h + 1) & (capacity - 1)
    mem.rejected[w] = mem.rejected[w] + 1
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
    mem.rejected[w] = 0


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
