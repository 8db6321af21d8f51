"""warp-touch: tactile-only object pose estimation with a dexterous hand.

Batched Warp kernels simulate many hand-object worlds on the CPU (or a GPU), an explorer
chooses where to touch, and a render-and-compare stage estimates the object's pose from the
contact cloud. Quaternions are Warp's (x, y, z, w) everywhere inside the package; files store
poses as 4x4 object-to-world matrices.
"""

__version__ = "0.1.0"
