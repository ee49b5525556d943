"""End to end on the twin through the four nodes over Zenoh: full seeded episodes, short."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from metadp_deploy.runtime.embedded import TwinRunConfig, run_twin
from metadp_deploy.runtime.episode import EpisodeConfig

pytestmark = pytest.mark.sim


def test_full_episode_sim_ur3_through_emulator_and_nodes() -> None:
    """sim-ur3: twin behind the UR emulator, UR socket client, driver/camera/policy/controller nodes."""
    results = run_twin(TwinRunConfig(robot="sim-ur3", policy="expert", episodes=1, seed=3))
    (res,) = results
    assert res.success, res.error
    assert 1 <= res.steps <= 25
    assert all(s.status == "arrived" for s in res.logs)
    assert all(s.position_error < 0.01 for s in res.logs), [round(s.position_error, 4) for s in res.logs]
    assert [s.meta_label for s in res.logs][:2] == ["pre-grasp", "grasp"]
    lat = res.latencies()
    assert lat["plan_time"] > 0 and lat["motion_time"] > 0
    assert all(0 <= s.frame_age < 2.0 for s in res.logs)


def test_full_episode_sim_panda_direct() -> None:
    results = run_twin(TwinRunConfig(robot="sim-panda", policy="expert", episodes=1, seed=1))
    assert results[0].success, results[0].error


def test_metadp_policy_path_through_the_nodes() -> None:
    """The real MetaDP network (tiny, untrained) in the policy node: point maps, predict, plan, move."""
    from metadp_deploy.policy.api import MetaDPPolicy
    from metadp_deploy.policy.config import preset
    from metadp_deploy.policy.language import InstructionBank
    from metadp_deploy.policy.model import MetaDPModel
    from metadp_deploy.runtime.predictor import MetaDPPredictor

    cfg = dataclasses.replace(
        preset("tiny").model,
        camera_names=("front",),
        meta_labels=("pre-grasp", "grasp", "raise", "pre-release", "release"),
        workspace_min=(-0.6, -0.6, -0.05),
        workspace_max=(0.6, 0.6, 0.6),
    )
    policy = MetaDPPolicy(
        MetaDPModel(cfg, load_backbone_weights=False), InstructionBank(cfg.language), seed=0
    )
    pred = MetaDPPredictor(policy)
    run = TwinRunConfig(
        robot="sim-ur3", backend="direct", episodes=1, seed=0, episode=EpisodeConfig(max_keyposes=2, steps=3)
    )
    (res,) = run_twin(run, predictor=pred)
    assert res.steps == 2 or res.success
    for s in res.logs:
        assert s.status in ("arrived", "refused"), s
        assert s.policy_time > 0 and s.pointmap_time > 0
        assert np.all(np.isfinite(s.target))
    json.dumps(res.to_dict())
