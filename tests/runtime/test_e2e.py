"""End to end on the twin through the four nodes over Zenoh: full seeded episodes, short."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from metadp_deploy.runtime.embedded import TwinRunConfig, run_twin
from metadp_deploy.runtime.episode import EpisodeConfig

pytestmark = pytest.mark.sim

#: Pre-grasp distance from the expert's that the shipped checkpoint must stay within on seed 1001, m (it
#: measured 0.9 mm there; CPUs with other vector units may round the network slightly differently).
PREGRASP_TOL = 0.010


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
    # The expert's own keyposes coincide with the reference recomputed from the scene at each stage.
    assert all(s.expert_position_error < 1e-3 for s in res.logs), [s.expert_position_error for s in res.logs]
    assert set(res.expert_errors()) == {s.meta_label for s in res.logs}


def test_full_episode_sim_panda_direct() -> None:
    results = run_twin(TwinRunConfig(robot="sim-panda", policy="expert", episodes=1, seed=1))
    assert results[0].success, results[0].error


def test_shipped_checkpoint_predicts_the_first_keypose_near_the_experts() -> None:
    """The packaged default checkpoint loads and, on an unseen seeded scene, predicts the pre-grasp within
    millimetres of the scripted expert's (median 1.9 mm over the 125 evaluation episodes)."""
    run = TwinRunConfig(
        robot="sim-ur3", backend="direct", episodes=1, seed=1001, episode=EpisodeConfig(max_keyposes=1)
    )
    (res,) = run_twin(run)
    (step,) = res.logs
    assert step.meta_label == "pre-grasp" and step.status == "arrived", step
    assert step.expert_position_error < PREGRASP_TOL, step.expert_position_error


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
        assert np.isfinite(s.expert_position_error) and s.expert_position_error > 1e-3  # untrained
    json.dumps(res.to_dict(), allow_nan=False)


def test_expert_error_table_and_json_without_nan() -> None:
    from metadp_deploy.commands.eval import expert_error_table
    from metadp_deploy.runtime.episode import EpisodeResult, StepLog

    logs = [
        StepLog(step=0, meta_label="grasp", status="arrived", expert_position_error=0.010),
        StepLog(step=1, meta_label="grasp", status="arrived", expert_position_error=0.030),
        StepLog(step=2, meta_label="raise", status="refused"),  # no reference: NaN, left out
    ]
    res = EpisodeResult(seed=0, success=False, steps=3, logs=logs)
    assert res.expert_errors() == {"grasp": [0.010, 0.030]}
    table = expert_error_table(res.expert_errors())
    assert table["grasp"]["median"] == pytest.approx(20.0) and table["grasp"]["count"] == 2
    assert table["grasp"]["p90"] == pytest.approx(28.0)
    row = json.loads(json.dumps(res.to_dict(), allow_nan=False))["log"][2]
    assert row["expert_position_error"] is None
