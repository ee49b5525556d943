"""Automatic pose generation on the UR3 kinematics, and the full synthetic pipeline through it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from metadp_deploy.calibration.board import BoardSpec
from metadp_deploy.calibration.detection import BoardDetector, estimate_board_pose
from metadp_deploy.calibration.geometry import (
    euler_xyz_to_matrix,
    invert,
    make_transform,
    pose_to_matrix,
    transform_error,
)
from metadp_deploy.calibration.handeye import Mode, View, solve_hand_eye
from metadp_deploy.calibration.poses import PoseGenConfig, PoseGenerationError, generate_poses
from metadp_deploy.calibration.synthetic import SyntheticBoardRenderer
from metadp_deploy.motion import URKinematics

K = np.array([[615.0, 0.0, 319.5], [0.0, 615.0, 239.5], [0.0, 0.0, 1.0]])
SIZE = (640, 480)
Q_START = np.array([0.0, -1.9, 1.6, -1.3, -1.5708, 0.3])


def _rig(mode: Mode) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(T_camera, T_target, T_cam_board at Q_START, T_hand_moving) ground truth."""
    spec = BoardSpec()
    kin = URKinematics("ur3")
    T_bh0 = pose_to_matrix(kin.forward(Q_START))
    if mode == "eye-to-hand":
        T_hand_board = make_transform(euler_xyz_to_matrix(math.pi, 0.0, 0.3), [-0.16, 0.13, 0.04])
        T_hand_board[:3, 3] = -T_hand_board[:3, :3] @ spec.center + [0.0, 0.0, 0.04]
        T_base_board0 = T_bh0 @ T_hand_board
        R_bc = euler_xyz_to_matrix(math.radians(12), math.radians(-8), 0.4)
        T_board_cam = make_transform(R_bc, spec.center - R_bc @ [0.0, 0.0, 0.7])
        T_base_cam = T_base_board0 @ T_board_cam
        return T_base_cam, T_hand_board, invert(T_board_cam), T_hand_board
    T_hand_cam = make_transform(euler_xyz_to_matrix(0.0, 0.0, math.pi / 2), [0.0, 0.06, 0.03])
    T_base_cam0 = T_bh0 @ T_hand_cam
    R_cb = euler_xyz_to_matrix(math.radians(10), math.radians(6), 0.2)
    T_cam_board0 = make_transform(R_cb, [0.0, 0.0, 0.5] - R_cb @ spec.center)
    return T_hand_cam, T_base_cam0 @ T_cam_board0, T_cam_board0, T_hand_cam


@pytest.mark.parametrize("mode", ["eye-to-hand", "eye-in-hand"])
def test_generated_poses_spread_30_deg_and_calibrate(mode: Mode) -> None:
    spec = BoardSpec()
    kin = URKinematics("ur3", max_joint_step=2.5)
    T_camera, T_target, T_cb0, T_hand_moving = _rig(mode)
    # the nominal mount is off by 2 cm and 2 degrees: the generator must cope
    nominal = T_hand_moving @ make_transform(euler_xyz_to_matrix(0.03, 0.0, 0.0), [0.02, -0.01, 0.01])
    floor = []

    def no_floor(q: np.ndarray) -> str | None:
        z = pose_to_matrix(kin.forward(q))[2, 3]
        floor.append(z)
        return "tcp below the table" if z < 0.05 else None

    plan = generate_poses(
        kin,
        Q_START,
        mode=mode,
        T_hand_moving=nominal,
        T_cam_board_start=T_cb0,
        spec=spec,
        K=K,
        image_size=SIZE,
        collision_check=no_floor,
        config=PoseGenConfig(n_poses=25, seed=1),
    )
    assert plan.q.shape == (25, 6)
    lo, hi = plan.spread_deg[:, 0], plan.spread_deg[:, 1]
    assert np.all(lo <= -29.9) and np.all(hi >= 29.9), plan.spread_deg
    assert len(floor) >= 25  # the checker ran on every accepted candidate
    for q, T_bh in zip(plan.q, plan.T_base_hand, strict=True):
        assert np.allclose(pose_to_matrix(kin.forward(q)), T_bh, atol=1e-6)
        assert no_floor(q) is None
    # render the TRUE views at the planned poses and calibrate
    renderer = SyntheticBoardRenderer(spec, K, SIZE)
    det = BoardDetector(spec)
    views = []
    for T_bh in plan.T_base_hand:
        if mode == "eye-to-hand":
            T_cb = invert(T_camera) @ T_bh @ T_target
        else:
            T_cb = invert(T_bh @ T_camera) @ T_target
        d = det.detect(renderer.render(T_cb))
        assert d is not None
        views.append(View(T_bh, estimate_board_pose(d, K, np.zeros(5), spec).T_cam_board, d))
    sol = solve_hand_eye(views, mode, K, np.zeros(5))
    dt, dr = transform_error(sol.T_camera, T_camera)
    assert dt < 1e-3 and math.degrees(dr) < 0.1


def test_unreachable_spread_fails_clearly() -> None:
    spec = BoardSpec()
    kin = URKinematics("ur3", max_joint_step=0.2)  # the wrist may barely move
    _, _, T_cb0, T_hand_moving = _rig("eye-to-hand")
    with pytest.raises(PoseGenerationError, match=r"cannot reach \+30 deg about the moving frame's x axis"):
        generate_poses(
            kin,
            Q_START,
            mode="eye-to-hand",
            T_hand_moving=T_hand_moving,
            T_cam_board_start=T_cb0,
            spec=spec,
            K=K,
            image_size=SIZE,
        )


def test_collision_checker_rejects_everything() -> None:
    spec = BoardSpec()
    kin = URKinematics("ur3", max_joint_step=2.5)
    _, _, T_cb0, T_hand_moving = _rig("eye-to-hand")
    with pytest.raises(PoseGenerationError, match=r"collision \(wall\)"):
        generate_poses(
            kin,
            Q_START,
            mode="eye-to-hand",
            T_hand_moving=T_hand_moving,
            T_cam_board_start=T_cb0,
            spec=spec,
            K=K,
            image_size=SIZE,
            collision_check=lambda q: "wall",
        )


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="spread_deg: expected"):
        PoseGenConfig(spread_deg=0.0)
    with pytest.raises(ValueError, match=r"n_poses: expected 3\.\.500"):
        PoseGenConfig(n_poses=2)
