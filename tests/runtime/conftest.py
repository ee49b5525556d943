"""Shared helpers of the runtime tests."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray

from metadp_deploy.data.labels import load_meta_labels
from metadp_deploy.motion.rotations import matrix_to_pose
from metadp_deploy.runtime.messages import CameraFrame, PredictRequest

#: ``adjust(meta_label, pose)``: the keypose to answer instead of the expert's ``pose`` ``(7,)``.
Adjust = Callable[[str, NDArray[np.float64]], NDArray[np.float64]]


class StageExpert:
    """A predictor that answers the scripted expert's keypose for the requested meta label, from the live
    twin scene, passed through ``adjust`` (a test's deliberate error). Hand :meth:`attach` to
    ``TwinRunConfig.inject`` so that it sees the twin; ``adjust`` is reset per episode by :meth:`attach`."""

    camera_names = ("front",)

    def __init__(self, adjust: Adjust, task: str = "peg-insertion") -> None:
        self.nodes: Any = None
        self.adjust = adjust
        self.stages = load_meta_labels().schedule(task).stages
        self.calls: dict[str, int] = {}

    def attach(self, nodes: Any, _episode: int) -> None:
        self.nodes = nodes
        self.calls = {}

    def __call__(
        self, frames: dict[str, CameraFrame], request: PredictRequest
    ) -> tuple[NDArray[np.float64], bool, float, float]:
        stage = self.stages.index(request.meta_label)
        with self.nodes.lock:
            kp = next(k for i, k in enumerate(self.nodes.env.task.expert()) if i == stage)
        self.calls[request.meta_label] = self.calls.get(request.meta_label, 0) + 1
        pose = np.asarray(matrix_to_pose(kp.T_base_tcp), np.float64)
        return self.adjust(request.meta_label, pose), bool(kp.gripper_open), 0.0, 0.0


@pytest.fixture
def stage_expert() -> type[StageExpert]:
    """The :class:`StageExpert` class (build it with the test's ``adjust``)."""
    return StageExpert
