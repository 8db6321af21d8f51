"""SHA-256 of the holder-off simulation: states and contacts over 30 random steps of four worlds
(the box-like cuboid and the generated tool, seed 3, one thread). Run before and after a change to
the touch kernels to check that the path without a holder is unchanged bit for bit on one
machine and Warp build (docs/holder.md)."""

import hashlib

import numpy as np

from warp_touch.env import TouchConfig, TouchEnv
from warp_touch.objects import make_primitive
from warp_touch.shapes import tool_shape


def main() -> None:
    objects = [make_primitive("cuboid", (0.08, 0.06, 0.1)), tool_shape()]
    env = TouchEnv(objects, 4, TouchConfig(threads=1), seed=3, device="cpu")
    env.reset()
    rng = np.random.default_rng(0)
    digest = hashlib.sha256()
    s = env.state
    for _ in range(30):
        env.step(rng.integers(0, 12, 4))
        for a in (s.wrist, s.object_pose, s.finger_bend, s.finger_stop, s.touch, s.boundary, s.memory, s.done,
                  s.contacts.point, s.contacts.normal, s.contacts.count):
            digest.update(a.numpy().tobytes())
    print(digest.hexdigest())


if __name__ == "__main__":
    main()
