"""6D rotations and xyzw quaternions."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from metadp_deploy.policy.rotation import (
    matrix_to_6d,
    matrix_to_quaternion_xyzw,
    quaternion_xyzw_to_matrix,
    rotation_6d_to_matrix,
    rotation_angle_between,
    wxyz_to_xyzw,
    xyzw_to_wxyz,
)


def _random_quats(n: int, seed: int = 0) -> torch.Tensor:
    q = torch.randn(n, 4, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    out: torch.Tensor = q / q.norm(dim=-1, keepdim=True)
    return out


def test_6d_round_trip_is_exact_for_rotations() -> None:
    r = quaternion_xyzw_to_matrix(_random_quats(256))
    d6 = matrix_to_6d(r)
    assert d6.shape == (256, 6)
    torch.testing.assert_close(d6[:, :3], r[:, :, 0])  # first column, then second
    torch.testing.assert_close(d6[:, 3:], r[:, :, 1])
    torch.testing.assert_close(rotation_6d_to_matrix(d6), r, atol=1e-12, rtol=0)


def test_6d_to_matrix_gives_proper_rotations_for_any_input() -> None:
    d6 = torch.randn(4, 5, 6, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    r = rotation_6d_to_matrix(d6)
    assert r.shape == (4, 5, 3, 3)
    eye = torch.eye(3, dtype=torch.float64).expand(4, 5, 3, 3)
    torch.testing.assert_close(r.transpose(-1, -2) @ r, eye, atol=1e-12, rtol=0)
    torch.testing.assert_close(torch.linalg.det(r), torch.ones(4, 5, dtype=torch.float64))
    # Gram-Schmidt keeps the direction of the first half.
    torch.testing.assert_close(r[..., :, 0], d6[..., :3] / d6[..., :3].norm(dim=-1, keepdim=True))


def test_quaternion_round_trip_xyzw_with_positive_w() -> None:
    q = _random_quats(512, seed=2)
    q = torch.where(q[:, 3:] < 0, -q, q)
    back = matrix_to_quaternion_xyzw(quaternion_xyzw_to_matrix(q))
    assert bool((back[:, 3] >= 0).all())
    torch.testing.assert_close(back, q, atol=1e-10, rtol=0)


def test_quaternion_convention_is_scalar_last() -> None:
    # 90 degrees about z: xyzw = (0, 0, sin 45°, cos 45°).
    s = np.sqrt(0.5)
    r = quaternion_xyzw_to_matrix(torch.tensor([0.0, 0.0, s, s], dtype=torch.float64))
    expected = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    torch.testing.assert_close(r, expected, atol=1e-12, rtol=0)
    q = torch.tensor([1.0, 2.0, 3.0, 4.0])
    assert xyzw_to_wxyz(q).tolist() == [4.0, 1.0, 2.0, 3.0]
    assert wxyz_to_xyzw(xyzw_to_wxyz(q)).tolist() == q.tolist()


def test_near_180_degree_rotations_are_stable() -> None:
    angles = torch.tensor([np.pi - 1e-7, np.pi, np.pi - 1e-3], dtype=torch.float64)
    axis = torch.tensor([0.3, -0.5, 0.8], dtype=torch.float64)
    axis = axis / axis.norm()
    q = torch.cat([axis[None] * torch.sin(angles / 2)[:, None], torch.cos(angles / 2)[:, None]], dim=1)
    r = quaternion_xyzw_to_matrix(q)
    back = quaternion_xyzw_to_matrix(matrix_to_quaternion_xyzw(r))
    torch.testing.assert_close(back, r, atol=1e-9, rtol=0)


def test_rotation_angle_between() -> None:
    q = torch.tensor([[0.0, 0.0, np.sin(0.25), np.cos(0.25)]], dtype=torch.float64)  # 0.5 rad about z
    ang = rotation_angle_between(torch.eye(3, dtype=torch.float64)[None], quaternion_xyzw_to_matrix(q))
    assert float(ang[0]) == pytest.approx(0.5, abs=1e-9)


@pytest.mark.parametrize(
    ("fn", "shape"),
    [(matrix_to_6d, (3, 4)), (rotation_6d_to_matrix, (5,)), (quaternion_xyzw_to_matrix, (3,))],
)
def test_bad_shapes_raise(fn: object, shape: tuple[int, ...]) -> None:
    with pytest.raises(ValueError, match="expected shape"):
        fn(torch.zeros(shape))  # type: ignore[operator]
