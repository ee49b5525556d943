"""Phase-aware recovery on the twin: a missed grasp shows in the gripper width; retried from pre-grasp."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray

from metadp_deploy.runtime.embedded import TwinRunConfig, run_twin
from metadp_deploy.runtime.episode import EpisodeConfig

pytestmark = pytest.mark.sim


@pytest.mark.parametrize("recovery", [False, True])
def test_an_empty_grasp_goes_back_to_pre_grasp(recovery: bool, stage_expert: Any) -> None:
    def first_grasp_misses(label: str, pose: NDArray[np.float64]) -> NDArray[np.float64]:
        """The first ``grasp`` 10 cm along x: the gripper closes on nothing there."""
        if label == "grasp" and expert.calls["grasp"] == 1:
            pose[0] += 0.10
        return pose

    expert = stage_expert(first_grasp_misses)
    cfg = TwinRunConfig(
        robot="sim-ur3",
        backend="direct",
        seed=1000,
        episodes=1,
        episode=EpisodeConfig(max_keyposes=10),
        recovery=recovery,
        inject=expert.attach,
    )
    (res,) = run_twin(cfg, predictor=expert)
    labels = [s.meta_label for s in res.logs]
    grasp = res.logs[1]
    assert grasp.meta_label == "grasp" and grasp.status == "arrived"
    assert grasp.signals["gripper_width"] < 0.005, grasp.signals  # closed on nothing: a robot sees that
    if recovery:
        assert res.success, (res.outcome, labels)
        assert labels[:4] == ["pre-grasp", "grasp", "pre-grasp", "grasp"], labels
        assert grasp.recovery.startswith("grasp → pre-grasp: gripper_width"), grasp.recovery
        assert res.logs[3].signals["gripper_width"] > 0.02  # the retried grasp holds the peg
    else:
        assert not res.success and res.cause == "grasp missed", (res.outcome, res.cause)
        assert labels[:3] == ["pre-grasp", "grasp", "raise"] and not any(s.recovery for s in res.logs)
