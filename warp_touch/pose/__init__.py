"""Pose estimation from tactile contact clouds: ``estimate(points, normals, vertices, faces, ...)``,
or many clouds in one call with ``estimate_batch([ContactCloud(...), ...])``.

Poses are 4x4 object-to-world matrices at this interface (Warp transforms, quaternion xyzw, inside).
"""

from warp_touch.pose.estimator import ContactCloud, PoseConfig, PoseEstimate, estimate, estimate_batch

__all__ = ["ContactCloud", "PoseConfig", "PoseEstimate", "estimate", "estimate_batch"]
