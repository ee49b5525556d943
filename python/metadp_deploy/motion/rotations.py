"""Small quaternion and rotation helpers (xyzw quaternions, right-handed, active rotations).

All functions take and return float64 numpy arrays. Quaternions are ``(4,)`` ``[qx, qy, qz, qw]``; rotation
matrices ``(3, 3)``; rotation vectors ``(3,)`` (axis × angle, radians); poses ``(7,)`` ``[x, y, z, qx, qy,
qz, qw]``
and homogeneous transforms ``(4, 4)``.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from metadp_deploy.transforms import matrix_to_pose, pose_to_matrix, quat_to_matrix
from metadp_deploy.transforms import matrix_to_quat as quat_from_matrix

F64 = NDArray[np.float64]

__all__ = [
    "check_pose",
    "matrix_to_pose",
    "pose_to_matrix",
    "quat_angle",
    "quat_conjugate",
    "quat_from_matrix",
    "quat_from_rotvec",
    "quat_multiply",
    "quat_normalize",
    "quat_slerp",
    "quat_to_matrix",
    "quat_to_rotvec",
]


def quat_normalize(q: ArrayLike, *, name: str = "quaternion") -> F64:
    """Unit quaternion of ``q`` ``(4,)``; ``ValueError`` naming ``name`` for a wrong shape, NaN or zero."""
    arr = np.asarray(q, dtype=np.float64)
    if arr.shape != (4,):
        raise ValueError(f"{name}: expected shape (4,) [qx, qy, qz, qw], got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains NaN or inf: {arr.tolist()}")
    n = float(np.linalg.norm(arr))
    if n < 1e-9:
        raise ValueError(f"{name}: zero-length quaternion")
    return arr / n


def check_pose(pose: ArrayLike, *, name: str = "pose", unit_tol: float = 1e-3) -> F64:
    """Validate a ``(7,)`` pose ``[x, y, z, qx, qy, qz, qw]`` and return it with a normalised quaternion.

    Raises:
        ValueError: wrong shape, NaN/inf, or a quaternion whose norm differs from 1 by more than ``unit_tol``.
    """
    arr = np.asarray(pose, dtype=np.float64)
    if arr.shape != (7,):
        raise ValueError(f"{name}: expected shape (7,) [x, y, z, qx, qy, qz, qw], got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains NaN or inf: {arr.tolist()}")
    n = float(np.linalg.norm(arr[3:]))
    if abs(n - 1.0) > unit_tol:
        raise ValueError(f"{name}: quaternion norm must be 1 (±{unit_tol}), got {n:.6f}")
    out = arr.copy()
    out[3:] /= n
    return out


def quat_multiply(a: F64, b: F64) -> F64:
    """Hamilton product ``a ⊗ b`` of two xyzw quaternions (apply ``b`` first, then ``a``)."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ]
    )


def quat_conjugate(q: F64) -> F64:
    """Inverse of a unit quaternion."""
    return np.array([-q[0], -q[1], -q[2], q[3]])


def quat_to_rotvec(q: F64) -> F64:
    """Rotation vector (axis × angle, angle in [0, π]) of a unit quaternion."""
    qq = q if q[3] >= 0 else -q
    s = float(np.linalg.norm(qq[:3]))
    if s < 1e-12:
        return 2.0 * qq[:3]
    angle = 2.0 * math.atan2(s, float(qq[3]))
    return np.asarray(qq[:3] / s * angle, dtype=np.float64)


def quat_from_rotvec(r: ArrayLike) -> F64:
    """Unit quaternion of a rotation vector ``(3,)``."""
    rv = np.asarray(r, dtype=np.float64)
    angle = float(np.linalg.norm(rv))
    if angle < 1e-12:
        return np.array([rv[0] / 2, rv[1] / 2, rv[2] / 2, 1.0]) / math.sqrt(1 + angle * angle / 4)
    axis = rv / angle
    s = math.sin(angle / 2)
    return np.array([axis[0] * s, axis[1] * s, axis[2] * s, math.cos(angle / 2)])


def quat_angle(a: F64, b: F64) -> float:
    """Geodesic angle between two unit quaternions, radians in [0, π]."""
    rel = quat_multiply(quat_conjugate(a), b)
    return 2.0 * math.atan2(float(np.linalg.norm(rel[:3])), abs(float(rel[3])))


def quat_slerp(a: F64, b: F64, s: float) -> F64:
    """Spherical linear interpolation from ``a`` (s=0) to ``b`` (s=1) along the shorter arc."""
    bb = b if float(np.dot(a, b)) >= 0 else -b
    rel = quat_multiply(quat_conjugate(a), bb)
    return quat_normalize(quat_multiply(a, quat_from_rotvec(s * quat_to_rotvec(rel))))
