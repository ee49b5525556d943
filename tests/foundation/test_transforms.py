"""Shared rotation conversions: round trips, the qw >= 0 sign rule, errors."""

from __future__ import annotations

import numpy as np
import pytest

from metadp_deploy.transforms import matrix_to_pose, matrix_to_quat, pose_to_matrix, quat_to_matrix


def test_round_trips(rng: np.random.Generator) -> None:
    for _ in range(200):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        R = quat_to_matrix(q)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        q2 = matrix_to_quat(R)
        assert q2[3] >= 0
        np.testing.assert_allclose(q2, q if q[3] >= 0 else -q, atol=1e-9)
        pose = np.concatenate([rng.normal(size=3), q2])
        np.testing.assert_allclose(matrix_to_pose(pose_to_matrix(pose)), pose, atol=1e-9)


def test_bad_input() -> None:
    with pytest.raises(ValueError, match="non-zero norm"):
        quat_to_matrix([0, 0, 0, 0])
    with pytest.raises(ValueError, match=r"pose: expected shape \(7,\)"):
        pose_to_matrix(np.zeros(6))
    with pytest.raises(ValueError, match=r"T: expected shape \(4, 4\)"):
        matrix_to_pose(np.eye(3))
