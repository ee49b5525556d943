"""The RealSense camera against the pyrealsense2 stand-in (tests/stand_ins/pyrealsense2)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from metadp_deploy.calibration.result import save_calibration
from metadp_deploy.cameras import CameraError, to_message
from metadp_deploy.cameras.realsense import RealSenseCamera


def test_calibrated_stream_size_K_pose_and_aligned_depth(
    realsense_stand_in: Any, make_calibration: Any
) -> None:
    rs = realsense_stand_in
    cal = make_calibration(width=1280, height=720)
    cam = RealSenseCamera("front", calibration=cal, fps=15)
    cam.connect()
    try:
        f = cam.read()
    finally:
        cam.close()
    assert f.rgb.shape == (720, 1280, 3) and f.rgb.dtype == np.uint8
    assert f.depth is not None and f.depth.dtype == np.uint16
    np.testing.assert_array_equal(f.depth, rs._scene_depth(1280, 720))  # aligned to colour
    np.testing.assert_array_equal(f.K, cal.intrinsics.K)  # the calibrated K, not the device's
    assert f.T_world_cam is not None
    np.testing.assert_array_equal(f.T_world_cam, cal.T_camera)
    assert f.depth_scale == pytest.approx(0.001)
    assert f.device_time == pytest.approx((123456.0 + (f.frame_number - 1) * 1000.0 / 15) / 1000.0)
    msg = to_message(f)
    msg.validate()
    assert msg.camera == "front" and abs(msg.t_capture - time.time()) < 1.0


def test_read_skips_frames_exposed_before_the_call(realsense_stand_in: Any) -> None:
    cam = RealSenseCamera("front", width=640, height=480, fps=30)
    cam.connect()
    try:
        first = cam.read()
        time.sleep(0.3)  # frames keep coming; the pipeline queues the newest one
        pipe = cam._pipe
        newest_at_call = pipe._newest()
        f = cam.read()
        assert f.frame_number - 1 > newest_at_call  # not the queued frame: one exposed after the call
        assert f.frame_number > first.frame_number and f.device_time > first.device_time
    finally:
        cam.close()


def test_repeated_frame_counter_is_skipped(realsense_stand_in: Any, monkeypatch: pytest.MonkeyPatch) -> None:
    rs = realsense_stand_in
    monkeypatch.setattr(rs, "DEVICES", [rs.Device("123", repeat_frame=2)])
    cam = RealSenseCamera("front", serial="123", fps=30)
    cam.connect()
    try:
        numbers = []
        for _ in range(4):
            numbers.append(cam.read().frame_number)
        assert cam._pipe.delivered.count(2) == 2  # the device did repeat frame index 2
        assert numbers == sorted(set(numbers))  # strictly increasing: the repeat was never returned
    finally:
        cam.close()


def test_colour_only_stream_and_device_intrinsics(realsense_stand_in: Any) -> None:
    cam = RealSenseCamera("wrist", width=848, height=480, fps=30, depth=False)
    with pytest.raises(CameraError, match="intrinsics unknown"):
        _ = cam.K
    cam.connect()
    try:
        f = cam.read()
    finally:
        cam.close()
    assert f.depth is None and f.rgb.shape == (480, 848, 3)
    intr = cam.intrinsics
    assert intr is not None and (intr.width, intr.height) == (848, 480) and intr.source == "camera"
    assert intr.K[0, 0] == pytest.approx(0.96 * 848) and intr.dist[0] == pytest.approx(0.01)
    assert f.T_world_cam is None and cam.T_world_cam() is None
    with pytest.raises(CameraError, match="no pose"):
        to_message(f)


def test_errors_name_the_camera(realsense_stand_in: Any, make_calibration: Any) -> None:
    with pytest.raises(ValueError, match="does not match the calibration's 1280x720"):
        RealSenseCamera("front", calibration=make_calibration(width=1280, height=720), width=640, height=480)
    with pytest.raises(ValueError, match="calibration is of camera 'front'"):
        RealSenseCamera("side", calibration=make_calibration(width=1280, height=720))
    with pytest.raises(ValueError, match="fps must be a positive integer"):
        RealSenseCamera("front", fps=0)
    cam = RealSenseCamera("front", width=1920, height=1080)
    with pytest.raises(CameraError, match=r"camera 'front': cannot start 1920x1080@30.*resolve"):
        cam.connect()
    with pytest.raises(CameraError, match="not connected"):
        cam.read()
    with pytest.raises(CameraError, match="serial 999"):
        RealSenseCamera("front", serial="999").connect()


def test_eye_in_hand_pose_needs_the_hand(realsense_stand_in: Any, make_calibration: Any) -> None:
    cal = make_calibration(width=1280, height=720, mode="eye-in-hand")
    cam = RealSenseCamera("front", calibration=cal)
    assert cam.T_world_cam() is None
    hand = np.eye(4)
    hand[:3, 3] = [0.3, 0.0, 0.2]
    pose = cam.T_world_cam(hand)
    assert pose is not None
    np.testing.assert_allclose(pose, hand @ cal.T_camera)


def test_runtime_cameras_from_calibration_files(
    realsense_stand_in: Any, tmp_path: Path, make_calibration: Any
) -> None:
    """``run``/``node --role camera``: NAME=SERIAL specs + a calibration folder → connected cameras at the
    calibration's resolution; bad specs are refused by name."""
    from metadp_deploy.runtime.hardware import CameraSpec, camera_specs, realsense_cameras

    save_calibration(tmp_path / "front.yaml", make_calibration(width=1280, height=720))
    serial = realsense_stand_in.DEVICES[0].serial
    cams = realsense_cameras(camera_specs([f"front={serial}"], tmp_path))
    try:
        f = cams[0].read()
        assert f.rgb.shape == (720, 1280, 3)
        to_message(f).validate()
    finally:
        for c in cams:
            c.close()
    with pytest.raises(ValueError, match="expected NAME=SERIAL"):
        camera_specs(["front"], tmp_path)
    with pytest.raises(ValueError, match="--calibration"):
        camera_specs([f"front={serial}"], None)
    # a deployment file's resolution must be the calibration's (its K holds for that size only)
    with pytest.raises(ValueError, match="does not match the calibration"):
        realsense_cameras((CameraSpec("front", serial, tmp_path / "front.yaml", 640, 480),))
