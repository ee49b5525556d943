"""The policy node's preprocessing: frames → the model's inputs with the workspace normalisation fused into
the one native call (``MetaDPPredictor.observe``), identical to normalising in torch afterwards."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from metadp_deploy.policy.api import MetaDPPolicy, Observation
from metadp_deploy.policy.config import preset
from metadp_deploy.policy.language import InstructionBank
from metadp_deploy.policy.model import MetaDPModel
from metadp_deploy.runtime.messages import CameraFrame, PredictRequest
from metadp_deploy.runtime.predictor import DEFAULT_SAMPLES, MetaDPPredictor, frames_to_observation


def _frames(rng: np.random.Generator, names: tuple[str, ...]) -> dict[str, CameraFrame]:
    out = {}
    for i, name in enumerate(names):
        depth = rng.integers(400, 1600, (480, 640), dtype=np.uint16)
        depth[rng.random((480, 640)) < 0.1] = 0
        T = np.eye(4)
        T[:3, 3] = [0.05 * i, -0.3, 0.8]
        T[:3, :3] = [[1, 0, 0], [0, -1, 0], [0, 0, -1]]
        out[name] = CameraFrame(
            camera=name,
            rgb=rng.integers(0, 256, (480, 640, 3), dtype=np.uint8),
            depth=depth,
            depth_scale=0.001,
            K=np.array([[600.0, 0, 320.5], [0, 600.0, 239.5], [0, 0, 1]]),
            T_world_cam=T,
            t_capture=0.0,
        )
    return out


def test_fused_normalisation_gives_the_same_keypose() -> None:
    cfg = dataclasses.replace(
        preset("tiny").model,
        camera_names=("front", "wrist"),
        meta_labels=("pre-grasp", "grasp"),
        workspace_min=(-0.6, -0.6, -0.05),
        workspace_max=(0.6, 0.6, 0.6),
    )
    policy = MetaDPPolicy(
        MetaDPModel(cfg, load_backbone_weights=False), InstructionBank(cfg.language), seed=0
    )
    pred = MetaDPPredictor(policy)
    frames = _frames(np.random.default_rng(0), cfg.camera_names)
    obs = pred.observe(frames)
    assert obs.normalized and obs.pcd.shape == (2, 3, *cfg.image_size)
    rgb, pcd = frames_to_observation(frames, cfg.camera_names, pred.observation)
    np.testing.assert_array_equal(obs.rgb, rgb)
    want = policy.workspace.normalize(torch.from_numpy(pcd), dim=-3).numpy()
    np.testing.assert_array_equal(obs.pcd, want)  # bit-identical, NaN in the same places
    assert np.isfinite(want).any() and np.isnan(want).any()
    ee = np.array([0.2, 0.0, 0.3, 0.0, 0.0, 0.0, 1.0])
    req = PredictRequest(
        meta_label="grasp", instruction="pick up the cube", ee_pose=ee, ee_open=1.0, steps=2, seed=3
    )
    pose, opened = pred.infer(obs, req)
    raw = Observation(rgb=rgb, pcd=pcd, camera_names=cfg.camera_names)
    kp = policy.predict(raw, ee, "grasp", "pick up the cube", steps=2, seed=3, samples=DEFAULT_SAMPLES)
    np.testing.assert_array_equal(pose[:3], kp.position)
    assert opened == kp.gripper_open
    # A request's own ``samples`` overrides the node's default (1: a single sample).
    one, _ = pred.infer(obs, dataclasses.replace(req, samples=1))
    single = policy.predict(raw, ee, "grasp", "pick up the cube", steps=2, seed=3)
    np.testing.assert_array_equal(one[:3], single.position)
    assert not np.array_equal(one[:3], pose[:3])
    # The node's call path is the same two steps.
    pose2, _, t_obs, t_policy = pred(frames, req)
    np.testing.assert_array_equal(pose2, pose)
    assert t_obs > 0 and t_policy > 0
