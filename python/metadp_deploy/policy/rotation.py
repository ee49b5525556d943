"""Rotation representations (torch, batched over any leading dimensions).

- 6D (Zhou et al., as in 3D Diffuser Actor): the first two **columns** of the rotation matrix, ``[c1; c2]``;
  back by Gram–Schmidt: ``x = a1/|a1|``, ``z = (x × a2)/|x × a2|``, ``y = z × x``, ``R = [x y z]``.
- Quaternions are **xyzw** (scalar last) at every public boundary of the project. The wxyz helpers are the
  internal form of the matrix conversion (PyTorch3D style) and are exported only for completeness.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = [
    "matrix_to_6d",
    "matrix_to_quaternion_wxyz",
    "matrix_to_quaternion_xyzw",
    "quaternion_wxyz_to_matrix",
    "quaternion_xyzw_to_matrix",
    "rotation_6d_to_matrix",
    "rotation_angle_between",
    "wxyz_to_xyzw",
    "xyzw_to_wxyz",
]


def _check_last(name: str, x: torch.Tensor, shape: tuple[int, ...]) -> None:
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    if tuple(x.shape[x.ndim - len(shape) :]) != shape or x.ndim < len(shape):
        raise ValueError(f"{name}: expected shape (..., {', '.join(map(str, shape))}), got {tuple(x.shape)}")


def matrix_to_6d(matrix: torch.Tensor) -> torch.Tensor:
    """``(..., 3, 3)`` rotation matrices → ``(..., 6)``: first column then second column."""
    _check_last("matrix", matrix, (3, 3))
    return torch.cat([matrix[..., :, 0], matrix[..., :, 1]], dim=-1)


def rotation_6d_to_matrix(d6: torch.Tensor) -> torch.Tensor:
    """``(..., 6)`` → ``(..., 3, 3)`` rotation matrices by Gram–Schmidt (columns ``x, y, z``).

    Any 6-vector whose two halves are not parallel maps to a proper rotation.
    """
    _check_last("d6", d6, (6,))
    a1, a2 = d6[..., :3], d6[..., 3:]
    x = F.normalize(a1, dim=-1)
    z = F.normalize(torch.cross(x, a2, dim=-1), dim=-1)
    y = torch.cross(z, x, dim=-1)
    return torch.stack([x, y, z], dim=-1)


def xyzw_to_wxyz(q: torch.Tensor) -> torch.Tensor:
    """Reorder ``(..., 4)`` quaternions from xyzw to wxyz."""
    _check_last("q", q, (4,))
    return torch.cat([q[..., 3:], q[..., :3]], dim=-1)


def wxyz_to_xyzw(q: torch.Tensor) -> torch.Tensor:
    """Reorder ``(..., 4)`` quaternions from wxyz to xyzw."""
    _check_last("q", q, (4,))
    return torch.cat([q[..., 1:], q[..., :1]], dim=-1)


def quaternion_wxyz_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """``(..., 4)`` wxyz quaternions (any non-zero norm; normalised here) → ``(..., 3, 3)``."""
    _check_last("q", q, (4,))
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    m = torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    )  # fmt: skip
    return m.reshape(*q.shape[:-1], 3, 3)


def matrix_to_quaternion_wxyz(matrix: torch.Tensor) -> torch.Tensor:
    """``(..., 3, 3)`` → ``(..., 4)`` unit wxyz quaternions with ``w >= 0``.

    Uses the best-conditioned of the four candidate formulas per matrix (numerically stable near 180°).
    """
    _check_last("matrix", matrix, (3, 3))
    m = matrix
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    # Four candidates, each 4·(component)² on the diagonal of its own formula.
    cand = torch.stack(
        [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], dim=-1
    )
    r = torch.sqrt(torch.clamp(cand, min=1e-12))  # 2·|component|
    q_w = torch.stack(
        [
            r[..., 0] ** 2,
            m[..., 2, 1] - m[..., 1, 2],
            m[..., 0, 2] - m[..., 2, 0],
            m[..., 1, 0] - m[..., 0, 1],
        ],
        dim=-1,
    )
    q_x = torch.stack(
        [
            m[..., 2, 1] - m[..., 1, 2],
            r[..., 1] ** 2,
            m[..., 1, 0] + m[..., 0, 1],
            m[..., 0, 2] + m[..., 2, 0],
        ],
        dim=-1,
    )
    q_y = torch.stack(
        [
            m[..., 0, 2] - m[..., 2, 0],
            m[..., 1, 0] + m[..., 0, 1],
            r[..., 2] ** 2,
            m[..., 2, 1] + m[..., 1, 2],
        ],
        dim=-1,
    )
    q_z = torch.stack(
        [
            m[..., 1, 0] - m[..., 0, 1],
            m[..., 0, 2] + m[..., 2, 0],
            m[..., 2, 1] + m[..., 1, 2],
            r[..., 3] ** 2,
        ],
        dim=-1,
    )
    all_q = torch.stack([q_w, q_x, q_y, q_z], dim=-2) / (2.0 * r[..., :, None])
    best = cand.argmax(dim=-1)
    q = torch.gather(all_q, -2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    q = F.normalize(q, dim=-1)
    return torch.where(q[..., :1] < 0, -q, q)


def quaternion_xyzw_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """``(..., 4)`` xyzw quaternions → ``(..., 3, 3)`` rotation matrices."""
    return quaternion_wxyz_to_matrix(xyzw_to_wxyz(q))


def matrix_to_quaternion_xyzw(matrix: torch.Tensor) -> torch.Tensor:
    """``(..., 3, 3)`` → ``(..., 4)`` unit xyzw quaternions with ``qw >= 0`` (project convention)."""
    return wxyz_to_xyzw(matrix_to_quaternion_wxyz(matrix))


def rotation_angle_between(r1: torch.Tensor, r2: torch.Tensor) -> torch.Tensor:
    """Geodesic angle (radians) between ``(..., 3, 3)`` rotations, ``(...,)`` in ``[0, π]``."""
    _check_last("r1", r1, (3, 3))
    _check_last("r2", r2, (3, 3))
    rel = r1.transpose(-1, -2) @ r2
    cos = (rel.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0
    return torch.arccos(torch.clamp(cos, -1.0, 1.0))
