"""Rotation-vector / quaternion / matrix conversions used by the UR client and the emulator.

UR reports orientations as rotation vectors (axis × angle, rad); the project uses quaternions xyzw.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray


def rotvec_to_quat(rv: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(3,)`` rotation vector (rad) → ``(4,)`` unit quaternion xyzw with ``qw >= 0``."""
    angle = float(np.linalg.norm(rv))
    if angle < 1e-12:
        return np.array([0.0, 0.0, 0.0, 1.0])
    axis = np.asarray(rv, dtype=np.float64) / angle
    s = math.sin(angle / 2.0)
    q = np.array([axis[0] * s, axis[1] * s, axis[2] * s, math.cos(angle / 2.0)])
    return q if q[3] >= 0 else -q


def quat_to_rotvec(q: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(4,)`` quaternion xyzw (any sign, normalised here) → ``(3,)`` rotation vector, angle in [0, π]."""
    qq = np.asarray(q, dtype=np.float64)
    qq = qq / np.linalg.norm(qq)
    if qq[3] < 0:
        qq = -qq
    s = float(np.linalg.norm(qq[:3]))
    if s < 1e-12:
        return np.zeros(3)
    angle = 2.0 * math.atan2(s, float(qq[3]))
    return np.asarray(qq[:3] / s * angle, dtype=np.float64)


def matrix_to_quat(r: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(3, 3)`` rotation matrix → ``(4,)`` unit quaternion xyzw with ``qw >= 0``."""
    m = np.asarray(r, dtype=np.float64)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
    out = np.array(q, dtype=np.float64)
    out /= np.linalg.norm(out)
    return out if out[3] >= 0 else -out


def quat_to_matrix(q: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(4,)`` quaternion xyzw → ``(3, 3)`` rotation matrix."""
    x, y, z, w = (float(v) for v in np.asarray(q, dtype=np.float64) / np.linalg.norm(q))
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def pose6_to_pose7(p: NDArray[np.float64]) -> NDArray[np.float64]:
    """UR pose ``(6,)`` ``[x, y, z, rx, ry, rz]`` → project pose ``(7,)`` ``[x, y, z, qx, qy, qz, qw]``."""
    arr = np.asarray(p, dtype=np.float64)
    return np.concatenate([arr[:3], rotvec_to_quat(arr[3:6])])


def pose7_to_pose6(p: NDArray[np.float64]) -> NDArray[np.float64]:
    """Project pose ``(7,)`` → UR pose ``(6,)`` with a rotation vector."""
    arr = np.asarray(p, dtype=np.float64)
    return np.concatenate([arr[:3], quat_to_rotvec(arr[3:7])])


def matrix_to_pose6(t: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(4, 4)`` transform → UR pose ``(6,)``."""
    return np.concatenate([t[:3, 3], quat_to_rotvec(matrix_to_quat(t[:3, :3]))])


def pose6_to_matrix(p: NDArray[np.float64]) -> NDArray[np.float64]:
    """UR pose ``(6,)`` → ``(4, 4)`` transform."""
    arr = np.asarray(p, dtype=np.float64)
    t = np.eye(4)
    t[:3, :3] = quat_to_matrix(rotvec_to_quat(arr[3:6]))
    t[:3, 3] = arr[:3]
    return t
