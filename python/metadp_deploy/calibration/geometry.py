"""Rigid-transform helpers used by calibration and capture (numpy only).

Conventions (see ``docs/architecture.md``): ``T_a_b`` is the 4×4 pose of frame b in frame a
(``p_a = T_a_b @ p_b``); poses as ``(7,)`` arrays are ``[x, y, z, qx, qy, qz, qw]`` (metres, unit
quaternion xyzw).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

# Re-exported: the conversions live in metadp_deploy.transforms, shared with the twin and the planner.
from metadp_deploy.transforms import matrix_to_pose as matrix_to_pose
from metadp_deploy.transforms import matrix_to_quat as matrix_to_quat
from metadp_deploy.transforms import pose_to_matrix as pose_to_matrix
from metadp_deploy.transforms import quat_to_matrix as quat_to_matrix

Mat4 = NDArray[np.float64]


def make_transform(rotation: ArrayLike, translation: ArrayLike) -> Mat4:
    """4×4 transform from a ``(3, 3)`` rotation matrix and a ``(3,)`` translation (metres)."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(rotation, dtype=np.float64).reshape(3, 3)
    T[:3, 3] = np.asarray(translation, dtype=np.float64).reshape(3)
    return T


def invert(T: ArrayLike) -> Mat4:
    """Inverse of a rigid ``(4, 4)`` transform (uses the transpose of the rotation)."""
    M = np.asarray(T, dtype=np.float64)
    R = M[:3, :3]
    t = M[:3, 3]
    return make_transform(R.T, -R.T @ t)


def rotvec_to_matrix(rotvec: ArrayLike) -> NDArray[np.float64]:
    """``(3, 3)`` rotation matrix of an axis-angle vector ``(3,)`` (radians; Rodrigues' formula)."""
    v = np.asarray(rotvec, dtype=np.float64).reshape(3)
    angle = float(np.linalg.norm(v))
    if angle < 1e-12:
        return np.eye(3)
    k = v / angle
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    R: NDArray[np.float64] = np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * (K @ K)
    return R


def matrix_to_rotvec(R: ArrayLike) -> NDArray[np.float64]:
    """Axis-angle vector ``(3,)`` (radians) of a ``(3, 3)`` rotation matrix."""
    q = matrix_to_quat(R)
    xyz = q[:3]
    s = float(np.linalg.norm(xyz))
    if s < 1e-12:
        return np.zeros(3)
    angle = 2.0 * math.atan2(s, float(q[3]))
    return np.asarray(xyz / s * angle, dtype=np.float64)


def euler_xyz_to_matrix(rx: float, ry: float, rz: float) -> NDArray[np.float64]:
    """Rotation ``Rx(rx) @ Ry(ry) @ Rz(rz)`` (radians, intrinsic x-y-z)."""
    return rotvec_to_matrix([rx, 0, 0]) @ rotvec_to_matrix([0, ry, 0]) @ rotvec_to_matrix([0, 0, rz])


def rotation_angle(R: ArrayLike) -> float:
    """Rotation angle of a ``(3, 3)`` rotation matrix, radians in ``[0, pi]``."""
    m = np.asarray(R, dtype=np.float64).reshape(3, 3)
    c = (float(np.trace(m)) - 1.0) / 2.0
    return math.acos(max(-1.0, min(1.0, c)))


def transform_error(T_est: ArrayLike, T_ref: ArrayLike) -> tuple[float, float]:
    """``(translation error in metres, rotation error in radians)`` between two 4×4 transforms."""
    A = np.asarray(T_est, dtype=np.float64)
    B = np.asarray(T_ref, dtype=np.float64)
    dt = float(np.linalg.norm(A[:3, 3] - B[:3, 3]))
    dr = rotation_angle(A[:3, :3].T @ B[:3, :3])
    return dt, dr


def average_transforms(transforms: list[Mat4]) -> Mat4:
    """Mean of several close rigid transforms (mean translation; chordal mean rotation via SVD).

    Raises:
        ValueError: the list is empty.
    """
    if not transforms:
        raise ValueError("average_transforms: need at least one transform, got 0")
    stack = np.stack([np.asarray(T, dtype=np.float64) for T in transforms])
    t = stack[:, :3, 3].mean(axis=0)
    M = stack[:, :3, :3].sum(axis=0)
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(U @ Vt)))])
    return make_transform(U @ D @ Vt, t)


def check_transform(T: ArrayLike, name: str, *, tol: float = 1e-5) -> Mat4:
    """Validate a rigid 4×4 transform and return it as float64.

    Raises:
        ValueError: wrong shape, non-finite values, a last row other than ``[0, 0, 0, 1]`` or a
            rotation block that is not orthonormal with determinant +1; the message names ``name``.
    """
    M = np.asarray(T, dtype=np.float64)
    if M.shape != (4, 4):
        raise ValueError(f"{name}: expected a 4x4 matrix, got shape {M.shape}")
    if not np.all(np.isfinite(M)):
        raise ValueError(f"{name}: contains NaN or inf")
    if not np.allclose(M[3], [0.0, 0.0, 0.0, 1.0], atol=tol):
        raise ValueError(f"{name}: last row must be [0, 0, 0, 1], got {M[3].tolist()}")
    R = M[:3, :3]
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > tol or np.linalg.det(R) < 0.0:
        raise ValueError(f"{name}: rotation block is not a proper rotation (orthonormality error {err:.2e})")
    return M
