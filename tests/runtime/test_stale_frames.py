"""``nodes.stale_frames``: why the policy node cannot use a camera's latest frame, named in its error."""

from __future__ import annotations

import numpy as np

from metadp_deploy.runtime.messages import CameraFrame
from metadp_deploy.runtime.nodes import stale_frames


def _frame(camera: str, t_capture: float) -> CameraFrame:
    return CameraFrame(
        camera=camera,
        rgb=np.zeros((4, 5, 3), dtype=np.uint8),
        depth=np.zeros((4, 5), dtype=np.uint16),
        depth_scale=0.001,
        K=np.array([[100.0, 0, 2.5], [0, 100.0, 2.0], [0, 0, 1]]),
        T_world_cam=np.eye(4),
        t_capture=t_capture,
    )


def test_fresh_frames_give_no_reason() -> None:
    latest = {"front": _frame("front", 100.0), "wrist": _frame("wrist", 100.5)}
    assert stale_frames(["front", "wrist"], latest, not_before=99.0, now=101.0, max_age=3.0) == []


def test_each_reason_is_named_per_camera() -> None:
    latest = {"front": _frame("front", 95.0), "wrist": _frame("wrist", 93.5)}
    reasons = stale_frames(["front", "wrist", "side"], latest, not_before=94.0, now=100.0, max_age=3.0)
    assert reasons == [
        # captured after the request began but too old: the case the earlier message listed as "[]"
        "front: 5.00 s old (limit 3.0 s)",
        "wrist: captured 0.50 s before the request",
        "side: no frame received",
    ]
