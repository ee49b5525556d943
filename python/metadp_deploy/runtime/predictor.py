"""Policy adapters for the policy node: camera frames + request → keypose.

- :class:`MetaDPPredictor`: the MetaDP network. Frames are fitted to the model's image size the way the
  training data were (centre crop or nearest resize), turned into organized world point maps with
  :func:`metadp_deploy.pointcloud.depth_to_points`, and passed to ``MetaDPPolicy.predict``.
- :class:`ExpertPredictor`: the twin's scripted expert behind the same interface (a reference run for the
  pipeline and the "expert" row of the success table; it needs the twin in the same process).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Iterator
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from metadp_deploy.motion.rotations import matrix_to_pose
from metadp_deploy.runtime.messages import CameraFrame, PredictRequest

logger = logging.getLogger(__name__)

__all__ = ["ExpertPredictor", "MetaDPPredictor", "frames_to_observation"]


def frames_to_observation(
    frames: dict[str, CameraFrame],
    camera_names: tuple[str, ...],
    image_size: tuple[int, int],
    *,
    fit: Literal["crop", "resize"] = "crop",
    min_depth: float = 0.0,
    max_depth: float = 10.0,
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """``(rgb, pcd)``, each ``(ncam, 3, H, W)`` float32 (RGB in [0, 1]; world XYZ metres, NaN invalid).

    Raises:
        ValueError: a camera is missing or a frame is smaller than ``image_size``.
    """
    from metadp_deploy.pointcloud import crop_frame, depth_to_points

    h, w = image_size
    rgbs, pcds = [], []
    for name in camera_names:
        if name not in frames:
            raise ValueError(f"frames: camera {name!r} is missing (have {sorted(frames)})")
        f = frames[name]
        rgb, depth, K = f.rgb, f.depth, f.K
        fh, fw = depth.shape
        if (fh, fw) != (h, w) and fit == "crop":
            if fh < h or fw < w:
                raise ValueError(f"camera {name!r}: frame {fh}x{fw} is smaller than the model's {h}x{w}")
            rgb_c, depth_c, K = crop_frame(rgb, depth, K, (h, w))
            if rgb_c is None or depth_c is None:
                raise ValueError(f"camera {name!r}: crop failed")
            rgb, depth = rgb_c, depth_c
        xyz = depth_to_points(
            depth, K, f.T_world_cam, f.depth_scale, min_depth=min_depth, max_depth=max_depth, organized=True
        )
        if xyz.shape[:2] != (h, w):  # fit == "resize": nearest neighbour, as the dataset does
            rows = (np.arange(h) * xyz.shape[0] / h).astype(np.int64)
            cols = (np.arange(w) * xyz.shape[1] / w).astype(np.int64)
            xyz = xyz[rows][:, cols]
            rgb = rgb[rows][:, cols]
        rgbs.append(np.ascontiguousarray(rgb.transpose(2, 0, 1), dtype=np.float32) / 255.0)
        pcds.append(np.ascontiguousarray(xyz.transpose(2, 0, 1), dtype=np.float32))
    return np.stack(rgbs), np.stack(pcds)


class MetaDPPredictor:
    """``MetaDPPolicy`` behind the policy node's predictor interface.

    Args:
        policy: a loaded ``metadp_deploy.policy.MetaDPPolicy``.
        fit: how frames larger than the model's input were fitted in training (``"crop"`` or ``"resize"``).
        min_depth, max_depth: valid depth range, metres.
        sampler: ``"ddpm"`` or ``"ddim"`` (None: the policy's default).
    """

    def __init__(
        self,
        policy: Any,
        *,
        fit: Literal["crop", "resize"] = "crop",
        min_depth: float = 0.0,
        max_depth: float = 10.0,
        sampler: str | None = None,
    ) -> None:
        self.policy = policy
        self.camera_names: tuple[str, ...] = tuple(policy.cfg.camera_names)
        h, w = policy.cfg.image_size
        self.image_size: tuple[int, int] = (int(h), int(w))
        self.fit: Literal["crop", "resize"] = fit
        self.min_depth = min_depth
        self.max_depth = max_depth
        self.sampler = sampler
        self._lock = threading.Lock()

    def __call__(
        self, frames: dict[str, CameraFrame], request: PredictRequest
    ) -> tuple[NDArray[np.float64], bool, float, float]:
        from metadp_deploy.policy.api import Observation

        t0 = time.perf_counter()
        rgb, pcd = frames_to_observation(
            frames,
            self.camera_names,
            self.image_size,
            fit=self.fit,
            min_depth=self.min_depth,
            max_depth=self.max_depth,
        )
        obs = Observation(rgb=rgb, pcd=pcd, camera_names=self.camera_names)
        t1 = time.perf_counter()
        with self._lock:
            kp = self.policy.predict(
                obs,
                request.ee_pose,
                request.meta_label,
                request.instruction,
                steps=request.steps or None,
                seed=None if request.seed < 0 else request.seed,
                sampler=self.sampler,
            )
        t2 = time.perf_counter()
        pose = np.concatenate(
            [np.asarray(kp.position, np.float64), np.asarray(kp.quaternion_xyzw, np.float64)]
        )
        pose[3:] /= np.linalg.norm(pose[3:])
        return pose, bool(kp.gripper_open), t1 - t0, t2 - t1


class ExpertPredictor:
    """The twin task's scripted expert: each request returns the expert's next keypose.

    Args:
        task: a ``metadp_deploy.sim.tasks`` task in the same process (after ``reset``).
        camera_names: cameras it waits for (it does not look at them).
        lock: the twin's PyBullet lock (the expert reads the live scene).
    """

    def __init__(self, task: Any, camera_names: tuple[str, ...], lock: Any) -> None:
        self.task = task
        self.camera_names = camera_names
        self._lock = lock
        self._it: Iterator[Any] | None = None

    def reset(self) -> None:
        """Restart the expert (after the task was reset)."""
        self._it = None

    def __call__(
        self, frames: dict[str, CameraFrame], request: PredictRequest
    ) -> tuple[NDArray[np.float64], bool, float, float]:
        t0 = time.perf_counter()
        with self._lock:
            if self._it is None:
                self._it = iter(self.task.expert())
            try:
                kp = next(self._it)
            except StopIteration:
                raise RuntimeError("the expert has no further keypose") from None
        pose = matrix_to_pose(kp.T_base_tcp)
        return pose, bool(kp.gripper_open), 0.0, time.perf_counter() - t0
