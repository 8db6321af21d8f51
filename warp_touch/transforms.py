"""Pose conversions at the package's boundaries.

Inside, poses are Warp transforms (x, y, z, qx, qy, qz, qw): quaternions in Warp's xyzw order
(SciPy's default, scalar last). Files hold 4x4 object-to-world matrices.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation
from warp_touch.errors import InputError


def transform_to_matrix(x) -> np.ndarray:
    """Transform(s) (..., 7) as x y z qx qy qz qw (xyzw) to (..., 4, 4) float64 matrices."""
    x = np.asarray(x, dtype=np.float64)
    m = np.zeros(x.shape[:-1] + (4, 4))
    m[..., :3, :3] = Rotation.from_quat(x[..., 3:7].reshape(-1, 4)).as_matrix().reshape(x.shape[:-1] + (3, 3))
    m[..., :3, 3] = x[..., :3]
    m[..., 3, 3] = 1.0
    return m


def matrix_to_transform(m) -> np.ndarray:
    """Rigid (..., 4, 4) matrices to (..., 7) float32 transforms x y z qx qy qz qw (xyzw)."""
    m = np.asarray(m, dtype=np.float64)
    q = Rotation.from_matrix(m[..., :3, :3].reshape(-1, 3, 3)).as_quat().reshape(m.shape[:-2] + (4,))
    return np.concatenate([m[..., :3, 3], q], axis=-1).astype(np.float32)


def parse_pose(text: str) -> np.ndarray:
    """ "x y z qx qy qz qw" (metres, xyzw quaternion) to a (4, 4) float64 matrix; ValueError
    naming the problem on bad input."""
    try:
        values = np.array([float(v) for v in text.replace(",", " ").split()])
    except ValueError:
        raise InputError(f'pose "{text}" is not 7 numbers "x y z qx qy qz qw"') from None
    if values.shape != (7,):
        raise InputError(f'pose "{text}" must have 7 numbers "x y z qx qy qz qw", got {values.size}')
    if not np.isfinite(values).all():
        raise InputError(f'pose "{text}" holds NaN or infinite values')
    norm = np.linalg.norm(values[3:])
    if norm < 1e-6:
        raise InputError(f'pose "{text}": the quaternion (qx qy qz qw) is zero')
    values[3:] /= norm
    return transform_to_matrix(values)
