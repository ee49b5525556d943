"""Fixtures for the data tests: synthetic episodes with real, checkable geometry.

The scene seen by every synthetic camera is a plane; depth, intrinsics and extrinsics are consistent, so the
world points the dataset produces can be checked against a NumPy back-projection.
"""

from __future__ import annotations

from collections.abc import Callable
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from metadp_deploy.data import CameraStream, Episode


def look_down_pose(x: float, y: float, z: float) -> np.ndarray:
    """Camera-to-world pose of a camera at (x, y, z) looking straight down (-z world), x_cam = x_world."""
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [x, y, z]
    return T


def intrinsics(h: int, w: int, f: float = 100.0) -> np.ndarray:
    return np.array([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]])


def backproject(depth_m: np.ndarray, K: np.ndarray, T: np.ndarray) -> np.ndarray:
    """NumPy reference: ``(H, W)`` metres → ``(H, W, 3)`` world points (NaN where depth <= 0)."""
    h, w = depth_m.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    z = depth_m.astype(np.float64)
    x = (u - K[0, 2]) * z / K[0, 0]
    y = (v - K[1, 2]) * z / K[1, 1]
    p = np.stack([x, y, z], -1) @ T[:3, :3].T + T[:3, 3]
    p[z <= 0] = np.nan
    return p


def quat_z(angle: float) -> list[float]:
    return [0.0, 0.0, float(np.sin(angle / 2)), float(np.cos(angle / 2))]


def make_episode(
    name: str = "ep0",
    *,
    task: str = "peg-insertion",
    num_frames: int = 30,
    keyframes: tuple[int, ...] = (0, 5, 10, 15, 20, 29),
    image_frames: tuple[int, ...] | None = None,
    cameras: tuple[tuple[str, int, int], ...] = (("front", 128, 128),),
    depth_dtype: str = "uint16",
    moving: bool = False,
    labelled: bool = True,
    seed: int = 0,
    instructions: tuple[str, ...] = ("insert the peg", "put the peg in the hole"),
) -> Episode:
    """A dense synthetic episode; images at the keyframes unless ``image_frames`` is given."""
    rng = np.random.default_rng(seed)
    t = np.arange(num_frames) * 0.1
    pos = np.stack(
        [0.3 + 0.01 * np.arange(num_frames), 0.1 * np.sin(t), 0.2 + 0.005 * np.arange(num_frames)], 1
    )
    quat = np.array([quat_z(a) for a in np.linspace(0, 1.0, num_frames)])
    quat[::3] *= -1.0  # same rotations, negative qw: the dataset must return qw >= 0
    opens = np.ones(num_frames, np.float32)
    opens[num_frames // 2 :] = 0.0
    q = rng.normal(size=(num_frames, 6))
    qd = rng.normal(size=(num_frames, 6))
    imf = np.asarray(image_frames if image_frames is not None else keyframes, np.int64)
    nimg = imf.size
    streams = []
    for c, (cam, h, w) in enumerate(cameras):
        K = intrinsics(h, w)
        base = look_down_pose(0.4 + 0.1 * c, 0.0, 1.0)
        T = np.stack([base @ _shift(0.01 * j) for j in range(nimg)]) if moving else base
        rgb = rng.integers(0, 256, (nimg, h, w, 3), dtype=np.uint8)
        depth_m = 0.8 + 0.2 * rng.random((nimg, h, w))
        depth_m[:, :2, :2] = 0.0  # invalid pixels
        if depth_dtype == "uint16":
            depth: Any = np.round(depth_m * 1000).astype(np.uint16)
            scale = 0.001
        else:
            depth = depth_m.astype(np.float32)
            scale = 1.0
        streams.append(CameraStream(cam, K, T, rgb, depth, scale))
    labels = (
        ("pre-grasp", "grasp", "raise", "pre-release", "release")[: len(keyframes) - 1] if labelled else ()
    )
    return Episode(
        name=name,
        task=task,
        variation=0,
        instructions=instructions,
        robot="ur3",
        timestamps=t,
        ee_pose=np.concatenate([pos, quat], 1),
        gripper_open=opens,
        gripper_width=np.where(opens > 0, 0.08, 0.02).astype(np.float32),
        joint_positions=q,
        joint_velocities=qd,
        keyframes=np.asarray(keyframes),
        image_frames=imf,
        cameras=tuple(streams),
        labels=labels,
        metadata={"operator": "test", "calibration_id": "cal-1"},
    )


def _shift(dx: float) -> np.ndarray:
    T = np.eye(4)
    T[0, 3] = dx
    return T


@pytest.fixture(scope="session")
def episode_factory() -> Callable[..., Episode]:
    """``make_episode(name, **options)``."""
    return make_episode


@pytest.fixture
def geom() -> SimpleNamespace:
    """Geometry helpers: ``backproject``, ``intrinsics``, ``look_down_pose``, ``quat_z``."""
    return SimpleNamespace(
        backproject=backproject, intrinsics=intrinsics, look_down_pose=look_down_pose, quat_z=quat_z
    )
