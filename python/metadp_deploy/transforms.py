"""Rotation and rigid-transform conversions shared by every subsystem.

Conventions: quaternions are ``(4,)`` float64 ``[qx, qy, qz, qw]`` (xyzw, active rotations, right-handed);
rotation matrices ``(3, 3)``; poses ``(7,)`` ``[x, y, z, qx, qy, qz, qw]`` (metres, unit quaternion);
homogeneous transforms ``(4, 4)``. Quaternions returned here have ``qw >= 0``.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["matrix_to_pose", "matrix_to_quat", "pose_to_matrix", "quat_to_matrix"]


def quat_to_matrix(q: ArrayLike) -> NDArray[np.float64]:
    """``(3, 3)`` rotation matrix of a quaternion ``[qx, qy, qz, qw]`` (normalised first).

    Raises:
        ValueError: the quaternion is not 4 values or has a zero or non-finite norm.
    """
    arr = np.asarray(q, dtype=np.float64)
    if arr.size != 4:
        raise ValueError(f"quaternion: expected 4 values [qx, qy, qz, qw], got shape {arr.shape}")
    x, y, z, w = arr.reshape(4)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if not math.isfinite(n) or n < 1e-12:
        raise ValueError(f"quaternion: expected a finite non-zero norm, got {[x, y, z, w]}")
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat(R: ArrayLike) -> NDArray[np.float64]:
    """Unit quaternion ``[qx, qy, qz, qw]`` with ``qw >= 0`` of a ``(3, 3)`` rotation matrix."""
    m = np.asarray(R, dtype=np.float64).reshape(3, 3)
    # Shepperd's method: branch on the largest diagonal term for numerical stability.
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0.0:
        s = math.sqrt(tr + 1.0) * 2.0
        q = np.array([(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s])
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2.0
        q = np.array([0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s])
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2.0
        q = np.array([(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s])
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2.0
        q = np.array([(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s])
    q = q / np.linalg.norm(q)
    if q[3] < 0.0:
        q = -q
    return np.asarray(q, dtype=np.float64)


def pose_to_matrix(pose: ArrayLike) -> NDArray[np.float64]:
    """``(4, 4)`` transform of a ``(7,)`` pose ``[x, y, z, qx, qy, qz, qw]`` (quaternion normalised)."""
    p = np.asarray(pose, dtype=np.float64)
    if p.shape != (7,):
        raise ValueError(f"pose: expected shape (7,) [x, y, z, qx, qy, qz, qw], got {p.shape}")
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(p[3:])
    T[:3, 3] = p[:3]
    return T


def matrix_to_pose(T: ArrayLike) -> NDArray[np.float64]:
    """``(7,)`` pose ``[x, y, z, qx, qy, qz, qw]`` (``qw >= 0``) of a ``(4, 4)`` transform."""
    M = np.asarray(T, dtype=np.float64)
    if M.shape != (4, 4):
        raise ValueError(f"T: expected shape (4, 4), got {M.shape}")
    return np.concatenate([M[:3, 3], matrix_to_quat(M[:3, :3])])
