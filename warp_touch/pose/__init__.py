"""Pose estimation from tactile contact clouds: ``estimate(points, normals, vertices, faces, ...)``.

Poses are 4x4 object-to-world matrices at this interface (Warp transforms, quaternion xyzw, inside).
"""

from warp_touch.pose.estimator import PoseConfig, PoseEstimate, estimate

__all__ = ["PoseConfig", "PoseEstimate", "estimate"]
