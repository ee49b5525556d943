"""Per-view PnP accuracy and the view gates."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from metadp_deploy.calibration.board import BoardSpec
from metadp_deploy.calibration.detection import (
    BoardDetector,
    Detection,
    PnPGate,
    ViewRejected,
    calibrate_intrinsics,
    estimate_board_pose,
)
from metadp_deploy.calibration.geometry import euler_xyz_to_matrix, make_transform, transform_error
from metadp_deploy.calibration.synthetic import SyntheticBoardRenderer

K = np.array([[615.0, 0.0, 319.5], [0.0, 615.0, 239.5], [0.0, 0.0, 1.0]])


def _pose(rx: float, ry: float, rz: float, z: float = 0.7) -> np.ndarray:
    spec = BoardSpec()
    R = euler_xyz_to_matrix(*np.radians([rx, ry, rz]))
    return make_transform(R, np.array([0.0, 0.0, z]) - R @ spec.center)


def test_single_view_pnp_is_sub_millimetre() -> None:
    spec = BoardSpec()
    r = SyntheticBoardRenderer(spec, K, (640, 480), noise_std=1.0)
    det = BoardDetector(spec)
    errs = []
    for angles in [(20, 10, 5), (-25, 15, 40), (10, -30, -20), (30, 20, 90)]:
        T = _pose(*angles)
        d = det.detect(r.render(T))
        assert d is not None and d.n_corners == 48
        p = estimate_board_pose(d, K, np.zeros(5), spec)
        dt, dr = transform_error(p.T_cam_board, T)
        errs.append(dt)
        assert math.degrees(dr) < 0.1
        assert p.rms_px < 0.3 and p.ambiguity_ratio > 2.5
    assert float(np.median(errs)) < 0.5e-3


def test_board_not_visible_returns_none() -> None:
    spec = BoardSpec()
    r = SyntheticBoardRenderer(spec, K, (640, 480))
    T = _pose(0, 0, 0)
    T[0, 3] += 2.0  # far out of the image
    assert BoardDetector(spec).detect(r.render(T)) is None


def test_too_oblique_view_is_rejected() -> None:
    spec = BoardSpec()
    r = SyntheticBoardRenderer(spec, K, (640, 480))
    T = _pose(0, 58, 0, z=0.6)
    d = BoardDetector(spec).detect(r.render(T))
    assert d is not None
    with pytest.raises(ViewRejected, match="board too oblique"):
        estimate_board_pose(d, K, np.zeros(5), spec, PnPGate(max_tilt_deg=45.0))


def test_too_few_corners_and_high_rms_are_rejected() -> None:
    spec = BoardSpec()
    r = SyntheticBoardRenderer(spec, K, (640, 480))
    d = BoardDetector(spec).detect(r.render(_pose(15, 10, 0)))
    assert d is not None
    few = Detection(d.ids[:8], d.image_points[:8], d.object_points[:8], d.n_markers)
    with pytest.raises(ViewRejected, match="too few corners: 8 < 12"):
        estimate_board_pose(few, K, np.zeros(5), spec)
    rng = np.random.default_rng(0)
    noisy = dataclasses.replace(d, image_points=d.image_points + rng.normal(0, 3.0, d.image_points.shape))
    with pytest.raises(ViewRejected, match="reprojection RMS"):
        estimate_board_pose(noisy, K, np.zeros(5), spec)


def test_planar_ambiguity_is_detected() -> None:
    """A small, far, nearly fronto-parallel patch of corners admits a flipped pose: rejected."""
    spec = BoardSpec()
    T = _pose(3, 2, 0, z=2.5)
    obj = spec.corner_points()[[0, 1, 2, 8, 9, 10, 16, 17, 18, 24, 25, 26]]
    pc = obj @ T[:3, :3].T + T[:3, 3]
    uv = pc[:, :2] / pc[:, 2:] * 615.0 + np.array([319.5, 239.5])
    uv += np.random.default_rng(1).normal(0, 0.3, uv.shape)
    det = Detection(np.arange(12, dtype=np.int32), uv, obj, 6)
    with pytest.raises(ViewRejected, match="ambiguous PnP"):
        estimate_board_pose(det, K, np.zeros(5), spec)


def test_bad_intrinsics_and_image_are_errors() -> None:
    spec = BoardSpec()
    with pytest.raises(ValueError, match="image: expected"):
        BoardDetector(spec).detect(np.zeros((10, 10), np.float32))
    d = Detection(np.arange(12, dtype=np.int32), np.zeros((12, 2)), spec.corner_points()[:12], 6)
    with pytest.raises(ValueError, match="K: expected a finite 3x3"):
        estimate_board_pose(d, np.eye(2), np.zeros(5), spec)


def test_intrinsics_from_board_views() -> None:
    spec = BoardSpec()
    r = SyntheticBoardRenderer(spec, K, (640, 480), noise_std=0.5)
    det = BoardDetector(spec)
    rng = np.random.default_rng(4)
    dets: list[Detection] = []
    while len(dets) < 12:
        rx, ry, rz = rng.uniform(-35, 35, 3)
        d = det.detect(r.render(_pose(rx, ry, rz, z=float(rng.uniform(0.55, 0.8)))))
        if d is not None:
            dets.append(d)
    K_est, dist, rms = calibrate_intrinsics(dets, (640, 480))
    assert rms < 0.3
    assert np.allclose(K_est[[0, 1], [0, 1]], [615.0, 615.0], rtol=5e-3)
    assert np.allclose(K_est[:2, 2], [319.5, 239.5], atol=2.0)
    assert dist.shape == (5,)
    # inside the area the views covered, the fitted distortion moves no pixel by more than 1 px
    import cv2

    edge = np.array(
        [[[160.0, 120.0]], [[480.0, 120.0]], [[160.0, 360.0]], [[480.0, 360.0]], [[320.0, 120.0]]]
    )
    und = cv2.undistortPoints(edge, K_est, dist, P=K_est).reshape(-1, 2)
    assert float(np.abs(und - edge.reshape(-1, 2)).max()) < 1.0
    with pytest.raises(ValueError, match="need at least 8 views"):
        calibrate_intrinsics(dets[:3], (640, 480))
