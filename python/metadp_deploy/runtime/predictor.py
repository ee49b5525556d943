"""Policy adapters for the policy node: camera frames + request → keypose.

- :class:`MetaDPPredictor`: the MetaDP network. Frames go through the training data's preprocessing
  (:func:`metadp_deploy.observation.observation_inputs` with the checkpoint's ``observation`` settings: centre
  crop or nearest resize, organized world point maps, depth range) and then to ``MetaDPPolicy.predict``.
- :class:`ExpertPredictor`: the twin's scripted expert behind the same interface (a reference run for the
  pipeline and the "expert" row of the success table; it needs the twin in the same process).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
from numpy.typing import NDArray

from metadp_deploy.motion.rotations import matrix_to_pose
from metadp_deploy.observation import CameraImages, ObservationConfig, observation_inputs
from metadp_deploy.runtime.messages import MAX_SAMPLES, CameraFrame, PredictRequest

logger = logging.getLogger(__name__)

__all__ = ["DEFAULT_SAMPLES", "ExpertPredictor", "MetaDPPredictor", "frames_to_observation"]

#: Keyposes the policy node samples per request unless the request asks otherwise
#: (``PredictRequest.samples``); it returns their consensus (``MetaDPPolicy.predict``). On the twin's
#: peg-insertion (seeds 1000-1024, direct backend) the shipped checkpoint succeeded in 12/25 episodes with
#: one sample, 18-19/25 with 3 or 5, 22/25 with 9 or 16 and 23/25 with 32: one sample often lands 10-180 mm
#: from the others. 16 costs about 3x one sample's policy time (runtime/README.md, "Consensus of samples").
DEFAULT_SAMPLES = 16


def frames_to_observation(
    frames: dict[str, CameraFrame],
    camera_names: tuple[str, ...],
    config: ObservationConfig,
    *,
    workspace: tuple[NDArray[np.float32], NDArray[np.float32]] | None = None,
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """``(rgb, pcd)``, each ``(ncam, 3, H, W)`` float32 (RGB in [0, 1]; world XYZ metres, NaN invalid), by
    the same function the training data went through (:func:`metadp_deploy.observation.observation_inputs`,
    all cameras in one native call). With ``workspace=(lo, hi)`` the points come normalised into that box's
    cube [-1, 1]³ in the same pass.

    Raises:
        ValueError: a camera is missing or a frame is smaller than the model's input (``fit="crop"``).
    """
    images = []
    for name in camera_names:
        if name not in frames:
            raise ValueError(f"frames: camera {name!r} is missing (have {sorted(frames)})")
        f = frames[name]
        images.append(CameraImages(f.rgb, f.K, f.T_world_cam, f.depth, f.depth_scale, None, name))
    return observation_inputs(images, config, workspace=workspace)


class MetaDPPredictor:
    """``MetaDPPolicy`` behind the policy node's predictor interface.

    Frames are preprocessed as the checkpoint's training data was (``policy.observation``: crop or resize,
    depth range), unless ``observation`` says otherwise.

    Args:
        policy: a loaded ``metadp_deploy.policy.MetaDPPolicy``.
        observation: the preprocessing (None: the policy's, from its checkpoint).
        sampler: ``"ddpm"`` or ``"ddim"`` (None: the policy's default).
        samples: keyposes sampled per request when the request leaves it to the node (its ``samples`` 0),
            1..``MAX_SAMPLES``; the consensus is returned.
    """

    def __init__(
        self,
        policy: Any,
        *,
        observation: ObservationConfig | None = None,
        sampler: str | None = None,
        samples: int = DEFAULT_SAMPLES,
    ) -> None:
        if type(samples) is not int or not 1 <= samples <= MAX_SAMPLES:
            raise ValueError(f"samples: expected an integer in 1..{MAX_SAMPLES}, got {samples!r}")
        self.samples = samples
        self.policy = policy
        self.camera_names: tuple[str, ...] = tuple(policy.cfg.camera_names)
        self.observation: ObservationConfig = observation or policy.observation
        if tuple(self.observation.image_size) != tuple(policy.cfg.image_size):
            raise ValueError(
                f"observation.image_size {self.observation.image_size} differs from the model's "
                f"{tuple(policy.cfg.image_size)}"
            )
        self.image_size: tuple[int, int] = self.observation.image_size
        self.sampler = sampler
        self._lock = threading.Lock()

    def observe(self, frames: dict[str, CameraFrame]) -> Any:
        """The frames as the model's ``Observation``: the checkpoint's preprocessing and the policy's
        workspace normalisation, in one native call."""
        from metadp_deploy.policy.api import Observation

        ws = self.policy.workspace
        rgb, pcd = frames_to_observation(
            frames, self.camera_names, self.observation, workspace=(ws.lo.numpy(), ws.hi.numpy())
        )
        return Observation(rgb=rgb, pcd=pcd, camera_names=self.camera_names, normalized=True)

    def infer(self, observation: Any, request: PredictRequest) -> tuple[NDArray[np.float64], bool]:
        """``(pose (7,), gripper_open)`` of the next keypose for an :meth:`observe` result."""
        with self._lock:
            kp = self.policy.predict(
                observation,
                request.ee_pose,
                request.meta_label,
                request.instruction,
                steps=request.steps or None,
                seed=None if request.seed < 0 else request.seed,
                sampler=self.sampler,
                samples=request.samples or self.samples,
            )
        pose = np.concatenate(
            [np.asarray(kp.position, np.float64), np.asarray(kp.quaternion_xyzw, np.float64)]
        )
        pose[3:] /= np.linalg.norm(pose[3:])
        return pose, bool(kp.gripper_open)

    def __call__(
        self, frames: dict[str, CameraFrame], request: PredictRequest
    ) -> tuple[NDArray[np.float64], bool, float, float]:
        t0 = time.perf_counter()
        obs = self.observe(frames)
        t1 = time.perf_counter()
        pose, gripper_open = self.infer(obs, request)
        return pose, gripper_open, t1 - t0, time.perf_counter() - t1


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
