"""The preprocessing path before the native one (numpy around pointproc's depth map, torch workspace
normalisation), kept as the reference for the tests and for ``benches/bench_observation.py``.

``camera_inputs_reference`` is ``metadp_deploy.observation.camera_inputs`` as it was before
``pointproc.preprocess_frames``; ``observation_reference`` stacks the cameras and normalises as the policy
does (``Workspace.normalize``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from metadp_deploy.observation import CameraImages, ObservationConfig, nearest_index
from metadp_deploy.pointcloud import crop_frame, depth_to_points
from metadp_deploy.policy.normalization import Workspace

F32 = NDArray[np.float32]


def camera_inputs_reference(
    rgb: NDArray[np.uint8],
    depth: NDArray[Any] | None,
    K: NDArray[np.float64],
    T_world_cam: NDArray[np.float64],
    config: ObservationConfig,
    *,
    depth_scale: float = 1.0,
    points: NDArray[np.float32] | None = None,
    camera: str = "camera",
) -> tuple[F32, F32]:
    """The pre-native ``observation.camera_inputs``, verbatim: one camera's frame → ``(rgb (3, H, W),
    xyz (3, H, W))`` float32 (numpy crop/gather/transpose around pointproc's organized depth map).

    Args:
        rgb: ``(h, w, 3)`` uint8.
        depth: ``(h, w)`` uint16 sensor units or float32 metres, or None when ``points`` are given.
        K: ``(3, 3)`` intrinsics of the full frame.
        T_world_cam: ``(4, 4)`` camera-to-world pose.
        config: the model's preprocessing.
        depth_scale: metres per depth unit.
        points: ``(h, w, 3)`` stored world points, used when ``depth`` is None.
        camera: the camera's name, for error messages.

    Raises:
        ValueError: no depth and no points, or a frame smaller than the model's input with ``fit="crop"``.
    """
    size_h, size_w = config.image_size
    h, w = rgb.shape[:2]
    if depth is None and points is None:
        raise ValueError(f"camera {camera!r}: no depth and no world points")
    if config.fit == "crop" and (h, w) != (size_h, size_w):
        if h < size_h or w < size_w:
            raise ValueError(
                f"camera {camera!r}: frame {h}x{w} is smaller than the model's {size_h}x{size_w}"
            )
        r0, c0 = (h - size_h) // 2, (w - size_w) // 2
        rgb_c, depth_c, K = crop_frame(rgb, depth, K, (size_h, size_w))
        if rgb_c is None:
            raise ValueError(f"camera {camera!r}: crop failed")
        rgb, depth = rgb_c, depth_c
        if points is not None:
            points = points[r0 : r0 + size_h, c0 : c0 + size_w]
    if depth is not None:
        xyz = depth_to_points(
            depth,
            K,
            T_world_cam,
            depth_scale,
            min_depth=config.min_depth,
            max_depth=config.max_depth,
            organized=True,
        )
    else:
        xyz = np.asarray(points, dtype=np.float32)
    if rgb.shape[:2] != (size_h, size_w):  # fit == "resize"
        rows, cols = nearest_index(rgb.shape[0], size_h), nearest_index(rgb.shape[1], size_w)
        rgb = rgb[rows][:, cols]
        xyz = xyz[rows][:, cols]
    rgb_out = np.multiply(rgb.transpose(2, 0, 1), np.float32(1.0 / 255.0), dtype=np.float32)
    xyz_out = np.ascontiguousarray(xyz.transpose(2, 0, 1), dtype=np.float32)
    return np.ascontiguousarray(rgb_out), xyz_out


def observation_reference(
    frames: list[CameraImages],
    config: ObservationConfig,
    workspace: tuple[Any, Any] | None = None,
) -> tuple[F32, F32]:
    """``(N, 3, H, W)`` RGB and XYZ by the old path: per camera, ``np.stack``, then the policy's
    ``Workspace.normalize`` (torch) when ``workspace`` is given."""
    pairs = [
        camera_inputs_reference(
            f.rgb,
            f.depth,
            f.K,
            f.T_world_cam,
            config,
            depth_scale=f.depth_scale,
            points=f.points,
            camera=f.camera,
        )
        for f in frames
    ]
    rgb = np.stack([p[0] for p in pairs])
    xyz = np.stack([p[1] for p in pairs])
    if workspace is not None:
        ws = Workspace(*workspace)
        xyz = ws.normalize(torch.from_numpy(xyz), dim=-3).numpy()
    return rgb, xyz
