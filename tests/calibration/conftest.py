"""Synthetic calibration rigs with known ground truth (cv2-warped board images, no simulator)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np
import pytest
from numpy.typing import NDArray

from metadp_deploy.calibration.board import BoardSpec
from metadp_deploy.calibration.detection import BoardDetector, ViewRejected, estimate_board_pose
from metadp_deploy.calibration.geometry import euler_xyz_to_matrix, invert, make_transform
from metadp_deploy.calibration.handeye import Mode, View
from metadp_deploy.calibration.synthetic import SyntheticBoardRenderer

K_D435 = np.array([[615.0, 0.0, 319.5], [0.0, 615.0, 239.5], [0.0, 0.0, 1.0]])
SIZE = (640, 480)


@dataclasses.dataclass
class SyntheticRig:
    """A camera and board whose true poses are known; ``views(angles)`` renders and detects."""

    mode: Mode
    spec: BoardSpec
    K: NDArray[np.float64]
    T_camera: NDArray[np.float64]  # T_base_cam (eye-to-hand) or T_hand_cam (eye-in-hand)
    T_target: NDArray[np.float64]  # T_hand_board (eye-to-hand) or T_base_board (eye-in-hand)
    renderer: SyntheticBoardRenderer
    detector: BoardDetector

    def hand_pose_for(self, T_cam_board: NDArray[np.float64]) -> NDArray[np.float64]:
        """The hand pose that produces the board view ``T_cam_board``."""
        if self.mode == "eye-to-hand":
            return self.T_camera @ T_cam_board @ invert(self.T_target)
        return self.T_target @ invert(T_cam_board) @ invert(self.T_camera)

    def view(
        self,
        T_cam_board: NDArray[np.float64],
        robot_noise: tuple[float, float] = (0.0, 0.0),
        *,
        rng: np.random.Generator | None = None,
    ) -> View | None:
        """Render, detect and PnP one view; the robot pose gets optional noise (m, rad)."""
        img = self.renderer.render(T_cam_board)
        det = self.detector.detect(img)
        if det is None:
            return None
        try:
            pose = estimate_board_pose(det, self.K, np.zeros(5), self.spec)
        except ViewRejected:
            return None
        T_hand = self.hand_pose_for(T_cam_board)
        if robot_noise != (0.0, 0.0) and rng is not None:
            dR = euler_xyz_to_matrix(*rng.normal(0.0, robot_noise[1], 3))
            T_hand = make_transform(T_hand[:3, :3] @ dR, T_hand[:3, 3] + rng.normal(0.0, robot_noise[0], 3))
        return View(T_base_hand=T_hand, T_cam_board=pose.T_cam_board, detection=det)

    def random_views(
        self, n: int, spread_deg: float, seed: int, *, robot_noise: tuple[float, float] = (0.0, 0.0)
    ) -> list[View]:
        """``n`` views with the board rotated uniformly by ±``spread_deg`` about each axis, 0.6-0.8 m away."""
        rng = np.random.default_rng(seed)
        out: list[View] = []
        while len(out) < n:
            R = euler_xyz_to_matrix(
                *np.radians(rng.uniform(-spread_deg, spread_deg, 3))
            ) @ euler_xyz_to_matrix(math.radians(8.0), 0.0, 0.0)
            t = np.array([0.0, 0.0, 0.7]) + rng.uniform(-0.06, 0.06, 3)
            v = self.view(make_transform(R, t - R @ self.spec.center), robot_noise, rng=rng)
            if v is not None:
                out.append(v)
        return out


def make_rig(mode: Mode, *, noise_std: float = 0.0) -> SyntheticRig:
    spec = BoardSpec()
    if mode == "eye-to-hand":
        T_camera = make_transform(euler_xyz_to_matrix(math.radians(-145.0), 0.1, 0.3), [0.3, -0.6, 0.7])
        T_target = make_transform(euler_xyz_to_matrix(0.05, -0.03, 1.6), [-0.18, -0.14, 0.08])
    else:
        T_camera = make_transform(euler_xyz_to_matrix(0.02, -0.04, math.pi / 2), [0.04, -0.06, 0.05])
        T_target = make_transform(euler_xyz_to_matrix(math.pi, 0.0, 0.2), [0.25, -0.14, 0.0])
    return SyntheticRig(
        mode=mode,
        spec=spec,
        K=K_D435,
        T_camera=T_camera,
        T_target=T_target,
        renderer=SyntheticBoardRenderer(spec, K_D435, SIZE, noise_std=noise_std, seed=3),
        detector=BoardDetector(spec),
    )


@pytest.fixture(scope="session")
def rig_factory() -> Callable[[Mode], SyntheticRig]:
    cache: dict[Mode, SyntheticRig] = {}

    def get(mode: Mode) -> SyntheticRig:
        if mode not in cache:
            cache[mode] = make_rig(mode)
        return cache[mode]

    return get
