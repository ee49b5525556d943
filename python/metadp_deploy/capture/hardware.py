"""Real-rig capture camera: a RealSense RGB-D stream aligned to colour, posed by a calibration file."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from numpy.typing import NDArray

from metadp_deploy._optional import require_package
from metadp_deploy.calibration.result import CameraCalibration
from metadp_deploy.capture.session import RGBDFrame


class RealSenseRGBDCamera:
    """Colour + depth (aligned to colour, z16 millimetres) from a RealSense, with its calibration.

    Args:
        calibration: the camera's calibration (its intrinsics size sets the stream mode).
        serial: device serial number (default: the first device).
        fps: stream rate.
    """

    def __init__(self, calibration: CameraCalibration, *, serial: str | None = None, fps: int = 30) -> None:
        rs = require_package("pyrealsense2", extra="realsense", dist_name="pyrealsense2")
        self._rs = rs
        self.calibration = calibration
        w, h = calibration.intrinsics.width, calibration.intrinsics.height
        self._pipeline = rs.pipeline()
        cfg = rs.config()
        if serial:
            cfg.enable_device(serial)
        cfg.enable_stream(rs.stream.color, w, h, rs.format.rgb8, fps)
        cfg.enable_stream(rs.stream.depth, w, h, rs.format.z16, fps)
        profile = self._pipeline.start(cfg)
        self._scale = float(profile.get_device().first_depth_sensor().get_depth_scale())
        self._align: Any = rs.align(rs.stream.color)

    @property
    def name(self) -> str:
        """Camera name (from the calibration file)."""
        return self.calibration.camera

    @property
    def K(self) -> NDArray[np.float64]:
        """Colour intrinsics from the calibration file."""
        return self.calibration.intrinsics.K

    def T_world_cam(self, T_base_hand: NDArray[np.float64]) -> NDArray[np.float64]:
        """Camera pose in the base frame (eye-in-hand: through the current hand pose)."""
        return self.calibration.T_base_cam(T_base_hand)

    def grab(self) -> RGBDFrame:
        """The first aligned frame received at least 50 ms after the call (older queued frames skipped)."""
        start = time.monotonic()
        while True:
            frames = self._align.process(self._pipeline.wait_for_frames(2000))
            stamp = time.monotonic()
            if stamp - start < 0.05:
                continue
            color = np.asarray(frames.get_color_frame().get_data(), dtype=np.uint8).copy()
            depth = np.asarray(frames.get_depth_frame().get_data(), dtype=np.uint16).copy()
            return RGBDFrame(rgb=color, depth=depth, depth_scale=self._scale, timestamp=stamp)

    def close(self) -> None:
        """Stop the stream."""
        self._pipeline.stop()
