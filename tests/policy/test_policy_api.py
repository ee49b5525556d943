"""Checkpoints and the inference API: save → load → identical outputs, bad input, NaN output."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from metadp_deploy.config import to_dict
from metadp_deploy.policy import (
    BatchError,
    CheckpointError,
    Keypose,
    MetaDPPolicy,
    Observation,
    PolicyOutputError,
    UnknownInstructionError,
)
from metadp_deploy.policy.checkpoint import load_checkpoint, save_checkpoint
from metadp_deploy.policy.config import LanguageConfig, ModelConfig
from metadp_deploy.policy.language import InstructionBank
from metadp_deploy.policy.model import MetaDPModel
from metadp_deploy.policy.synthetic import SyntheticKeyposeDataset


def _observation(ds: SyntheticKeyposeDataset, i: int = 0) -> tuple[Observation, np.ndarray]:
    item = ds[i]
    return Observation(item["rgb"].numpy(), item["pcd"].numpy(), item["camera_names"]), item[
        "ee_pose"
    ].numpy()


def _save(tmp_path: Path, cfg: ModelConfig, instructions: dict[str, torch.Tensor] | None = None) -> Path:
    torch.manual_seed(0)
    model = MetaDPModel(cfg)
    with torch.no_grad():  # make t and m matter
        model.control.time_film.weight.normal_(0, 0.05)
        if model.control.meta_film is not None:
            model.control.meta_film.weight.normal_(0, 0.05)
    bank = InstructionBank(cfg.language, instructions)
    bank.embed(["pick up the red block and put it on the goal"]) if cfg.language.kind == "hash" else None
    return save_checkpoint(
        tmp_path / "ckpt", {"step": 3, "model": to_dict(cfg)}, model.state_dict(), bank.cache
    )


def test_save_load_gives_identical_predictions(
    tmp_path: Path, tiny_cfg: ModelConfig, dataset: SyntheticKeyposeDataset
) -> None:
    folder = _save(tmp_path, tiny_cfg)
    assert {p.name for p in folder.iterdir()} == {
        "config.json",
        "model.safetensors",
        "instructions.safetensors",
    }
    cfg_json = json.loads((folder / "config.json").read_text())
    assert cfg_json["model"]["meta_labels"] == list(tiny_cfg.meta_labels)
    assert cfg_json["model"]["workspace_min"] == list(tiny_cfg.workspace_min)
    obs, ee = _observation(dataset)
    instr = "pick up the red block and put it on the goal"
    a = MetaDPPolicy.from_checkpoint(folder).predict(obs, ee, "grasp", instr, steps=5, seed=3, sampler="ddim")
    b = MetaDPPolicy.from_checkpoint(folder / "config.json").predict(
        obs, ee, "grasp", instr, steps=5, seed=3, sampler="ddim"
    )
    assert isinstance(a, Keypose)
    np.testing.assert_array_equal(a.position, b.position)
    np.testing.assert_array_equal(a.quaternion_xyzw, b.quaternion_xyzw)
    assert a.gripper_open == b.gripper_open and a.steps == 5 and a.sampler == "ddim"
    assert a.position.shape == (3,) and a.quaternion_xyzw.shape == (4,) and a.quaternion_xyzw[3] >= 0
    assert abs(np.linalg.norm(a.quaternion_xyzw) - 1) < 1e-6
    # the meta label conditions the output (control weights are non-zero here)
    c = MetaDPPolicy.from_checkpoint(folder).predict(obs, ee, "raise", instr, steps=5, seed=3, sampler="ddim")
    assert not np.allclose(a.position, c.position)


def test_seed_and_reset_make_predictions_reproducible(
    tmp_path: Path, tiny_cfg: ModelConfig, dataset: SyntheticKeyposeDataset
) -> None:
    policy = MetaDPPolicy.from_checkpoint(_save(tmp_path, tiny_cfg))
    obs, ee = _observation(dataset)
    instr = "pick up the red block and put it on the goal"
    first = policy.predict(obs, ee, "grasp", instr, steps=4, sampler="ddim")
    second = policy.predict(obs, ee, "grasp", instr, steps=4, sampler="ddim")
    assert not np.array_equal(first.position, second.position)  # the policy's generator moved on
    policy.reset()
    again = policy.predict(obs, ee, "grasp", instr, steps=4, sampler="ddim")
    np.testing.assert_array_equal(first.position, again.position)


def test_known_instruction_needs_no_language_model(
    tmp_path: Path, tiny_cfg: ModelConfig, dataset: SyntheticKeyposeDataset
) -> None:
    cfg = dataclasses.replace(tiny_cfg, language=LanguageConfig(kind="minilm"))
    folder = _save(tmp_path, cfg, {"insert the peg": torch.randn(6, 384)})
    policy = MetaDPPolicy.from_checkpoint(folder)
    obs, ee = _observation(dataset)
    kp = policy.predict(obs, ee, "pre-grasp", "insert the peg", steps=2, sampler="ddim", seed=0)
    assert np.isfinite(kp.position).all() and policy.bank._encoder is None


def test_unknown_instruction_without_encoder(
    tmp_path: Path, tiny_cfg: ModelConfig, dataset: SyntheticKeyposeDataset
) -> None:
    emb = tmp_path / "emb.safetensors"
    from metadp_deploy.policy.language import save_embeddings

    save_embeddings(emb, {"lift the green block": torch.randn(4, 16)})
    cfg = dataclasses.replace(tiny_cfg, language=LanguageConfig(kind="precomputed", path=str(emb), dim=16))
    policy = MetaDPPolicy.from_checkpoint(_save(tmp_path, cfg))
    obs, ee = _observation(dataset)
    policy.predict(obs, ee, "grasp", "lift the green block", steps=1, sampler="ddim", seed=0)
    with pytest.raises(UnknownInstructionError, match="stack the cups"):
        policy.predict(obs, ee, "grasp", "stack the cups", steps=1, sampler="ddim")


def test_bad_inputs_raise_clear_errors(
    tmp_path: Path, tiny_cfg: ModelConfig, dataset: SyntheticKeyposeDataset
) -> None:
    policy = MetaDPPolicy.from_checkpoint(_save(tmp_path, tiny_cfg))
    obs, ee = _observation(dataset)
    instr = "pick up the red block and put it on the goal"

    def run(o: Observation = obs, pose: object = ee, label: str = "grasp") -> Keypose:
        return policy.predict(o, pose, label, instr, steps=1, sampler="ddim", seed=0)  # type: ignore[arg-type]

    with pytest.raises(BatchError, match="unknown label 'twist'"):
        run(label="twist")
    with pytest.raises(BatchError, match="camera_names"):
        run(Observation(obs.rgb[:1], obs.pcd[:1], ("front",)))
    with pytest.raises(BatchError, match=r"rgb: expected shape"):
        run(Observation(np.zeros((2, 3, 16, 16), np.float32), obs.pcd, obs.camera_names))
    with pytest.raises(BatchError, match="floating-point"):
        run(Observation((np.asarray(obs.rgb) * 255).astype(np.uint8), obs.pcd, obs.camera_names))
    bad_pose = ee.copy()
    bad_pose[0] = np.nan
    with pytest.raises(BatchError, match="ee_pose: contains NaN"):
        run(pose=bad_pose)
    with pytest.raises(BatchError, match=r"ee_pose: expected shape \(7,\)"):
        run(pose=ee[:6])
    with pytest.raises(BatchError, match="unit norm"):
        run(pose=np.r_[ee[:3], 0.0, 0.0, 0.0, 2.0])
    pcd = np.array(obs.pcd)
    pcd[0, 0, 0, 0] = np.inf
    with pytest.raises(BatchError, match="inf"):
        run(Observation(obs.rgb, pcd, obs.camera_names))
    with pytest.raises(BatchError, match="no valid point"):
        run(Observation(obs.rgb, np.full_like(pcd, np.nan), obs.camera_names))
    with pytest.raises(BatchError, match=r"\[0, 1\]"):
        run(Observation(np.asarray(obs.rgb) * 3, obs.pcd, obs.camera_names))
    # a permutation of the model's cameras is reordered, not rejected
    swapped = Observation(
        np.asarray(obs.rgb)[::-1].copy(), np.asarray(obs.pcd)[::-1].copy(), ("wrist", "front")
    )
    np.testing.assert_array_equal(run(swapped).position, run().position)


def test_nan_output_raises_instead_of_returning(
    tmp_path: Path, tiny_cfg: ModelConfig, dataset: SyntheticKeyposeDataset, monkeypatch: pytest.MonkeyPatch
) -> None:
    policy = MetaDPPolicy.from_checkpoint(_save(tmp_path, tiny_cfg))
    obs, ee = _observation(dataset)
    monkeypatch.setattr(policy.model, "head", lambda *a, **k: torch.full((1, 10), float("nan")))
    with pytest.raises(PolicyOutputError, match="non-finite"):
        policy.predict(
            obs, ee, "grasp", "pick up the red block and put it on the goal", steps=2, sampler="ddim"
        )


def test_config_weight_mismatch_is_detected(tmp_path: Path, tiny_cfg: ModelConfig) -> None:
    folder = _save(tmp_path, tiny_cfg)
    cfg = json.loads((folder / "config.json").read_text())
    cfg["model"]["width"] = 30
    cfg["model"]["heads"] = 3
    (folder / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match=r"do not match the model config.*wrong shape"):
        MetaDPPolicy.from_checkpoint(folder)
    cfg["model"] = to_dict(dataclasses.replace(tiny_cfg, use_ee_token=False))
    (folder / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="unexpected"):
        MetaDPPolicy.from_checkpoint(folder)
    cfg["model"]["width"] = "wide"
    (folder / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match=r"model\.width"):
        load_checkpoint(folder)
    with pytest.raises(CheckpointError, match="neither a checkpoint"):
        load_checkpoint(tmp_path / "missing")


def test_checkpoint_write_is_atomic(
    tmp_path: Path, tiny_cfg: ModelConfig, monkeypatch: pytest.MonkeyPatch
) -> None:
    folder = _save(tmp_path, tiny_cfg)
    before = (folder / "model.safetensors").read_bytes()

    def boom(*args: object, **kwargs: object) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", boom)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(folder, {"model": to_dict(tiny_cfg)}, {}, {}, trainer_state={"x": 1})
    assert (folder / "model.safetensors").read_bytes() == before  # the old checkpoint is intact
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no temporary left


@pytest.mark.parametrize("mode", ["cached", "uncached", "naive"])
@pytest.mark.parametrize("sampler", ["ddim", "ddpm"])
def test_consensus_of_samples_is_the_medoid_of_a_batch_of_the_observation(
    tmp_path: Path, tiny_cfg: ModelConfig, dataset: SyntheticKeyposeDataset, mode: str, sampler: str
) -> None:
    """``samples=K``: K chains of one encoding (views of it) give the rows a real batch of K copies of the
    observation gives with the same noise, and the keypose is the row whose position has the smallest summed
    distance to the others, with that row's rotation and gripper."""
    from metadp_deploy.policy.rotation import matrix_to_quaternion_xyzw, rotation_6d_to_matrix

    policy = MetaDPPolicy.from_checkpoint(_save(tmp_path, tiny_cfg))
    obs, ee = _observation(dataset)
    instr = "pick up the red block and put it on the goal"
    k = 5
    kp = policy.predict(obs, ee, "grasp", instr, steps=4, seed=3, sampler=sampler, mode=mode, samples=k)  # type: ignore[arg-type]
    assert kp.samples == k
    # the reference: the observation copied into a batch of K, encoded and sampled as a batch
    rgb, pcd = policy._observation(obs)
    ws = policy.workspace
    lang, lang_mask = policy.bank.batch([instr] * k, policy.device)
    args = (
        rgb[None].repeat(k, 1, 1, 1, 1),
        ws.normalize(pcd, dim=-3)[None].repeat(k, 1, 1, 1, 1),
        lang,
        lang_mask,
        ws.normalize(torch.as_tensor(ee[:3], dtype=torch.float32))[None].repeat(k, 1),
    )
    meta = torch.full((k,), tiny_cfg.meta_labels.index("grasp"), dtype=torch.int64)
    with torch.inference_mode():
        res = policy.diffusion.sample(
            policy.model,
            policy.model.encode(*args),
            meta,
            generator=torch.Generator().manual_seed(3),
            sampler=sampler,  # type: ignore[arg-type]
            steps=4,
        )
    rows = ws.denormalize(res.pos.float()).double().numpy()
    assert np.ptp(rows, axis=0).max() > 1e-4, "the K chains should differ"
    dist = np.linalg.norm(rows[:, None] - rows[None], axis=-1)
    best = int(np.argmin(dist.sum(axis=1)))
    np.testing.assert_allclose(kp.position, rows[best], atol=1e-6)
    quat = matrix_to_quaternion_xyzw(rotation_6d_to_matrix(res.rot6d[best : best + 1].float()))[0]
    np.testing.assert_allclose(kp.quaternion_xyzw, quat.double().numpy(), atol=1e-5)
    assert kp.gripper_open == bool(res.open_logit[best] > 0)
    assert kp.spread == pytest.approx(float(np.median(np.delete(dist[best], best))), abs=1e-6)


def test_samples_is_validated_and_one_sample_is_the_plain_prediction(
    tmp_path: Path, tiny_cfg: ModelConfig, dataset: SyntheticKeyposeDataset
) -> None:
    policy = MetaDPPolicy.from_checkpoint(_save(tmp_path, tiny_cfg))
    obs, ee = _observation(dataset)
    instr = "pick up the red block and put it on the goal"
    for bad in (0, 65, 2.5, True, "3"):
        with pytest.raises(BatchError, match="samples"):
            policy.predict(obs, ee, "grasp", instr, steps=4, seed=3, samples=bad)  # type: ignore[arg-type]
    one = policy.predict(obs, ee, "grasp", instr, steps=4, seed=3, sampler="ddim", samples=1)
    plain = policy.predict(obs, ee, "grasp", instr, steps=4, seed=3, sampler="ddim")
    np.testing.assert_array_equal(one.position, plain.position)
    assert one.samples == 1 and one.spread == 0.0
