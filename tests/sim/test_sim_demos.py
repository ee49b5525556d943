"""Demo generation: store format, dataset loading, resumability, determinism, the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from metadp_deploy.sim.demos import MANIFEST, DemoConfig, episode_name, generate_demos

pytestmark = pytest.mark.sim


def test_cli_generate_resume_and_load(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from metadp_deploy import cli
    from metadp_deploy.data import EpisodeStore

    out = tmp_path / "peg"
    args = ["sim-demos", "--task", "peg-insertion", "--robot", "sim-ur3", "--out", str(out), "--seed", "3"]
    assert cli.main([*args, "--episodes", "1", "--no-progress"]) == 0
    assert "1/1 episodes (1 written" in capsys.readouterr().out
    assert cli.main([*args, "--episodes", "1", "--no-progress", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert doc["episodes"] == 1 and doc["written"] == 0 and doc["skipped"] == 1
    # asking for more adds only the missing one; a rerun skips everything
    more = generate_demos(DemoConfig(task="peg-insertion", out=out, episodes=2, seed=3), progress=False)
    assert more.written == 1 and more.skipped == 1
    again = generate_demos(DemoConfig(task="peg-insertion", out=out, episodes=2, seed=3), progress=False)
    assert again.written == 0 and again.skipped == 2
    store = EpisodeStore(out)
    assert store.names() == [episode_name("peg-insertion", 3, i) for i in range(2)]
    ep = store.read(store.names()[0])
    assert (
        ep.task == "peg-insertion"
        and ep.robot == "ur3"
        and ep.instructions[0] == "insert the peg into the hole"
    )
    assert ep.labels == ("pre-grasp", "grasp", "raise", "pre-release", "release")
    cam = ep.camera("front")
    assert cam.rgb.shape[1:] == (480, 640, 3) and cam.depth is not None and cam.depth.dtype == np.uint16
    torch = pytest.importorskip("torch")
    from metadp_deploy.data.dataset import KeyposeDataset

    ds = KeyposeDataset(out)
    assert len(ds) == 2 * 5
    sample = ds[0]
    assert sample["meta_label"] == "pre-grasp" and sample["task"] == "peg-insertion"
    assert isinstance(sample["rgb"], torch.Tensor) and sample["rgb"].shape[0] == 1
    assert np.isfinite(sample["pcd"].numpy()).mean() > 0.9


def test_rollouts_are_deterministic() -> None:
    from metadp_deploy.sim.env import TwinEnv

    runs = []
    for _ in range(2):
        with TwinEnv("peg-insertion") as env:  # a fresh world per episode, as the generator does
            env.reset(seed=9, variation=0)
            runs.append(env.run_expert(images=False))
    a, b = runs
    assert a.success and b.success
    np.testing.assert_array_equal(np.stack(a.q), np.stack(b.q))
    assert a.keyframes == b.keyframes


def test_failures_are_dropped_counted_and_remembered(tmp_path: Path) -> None:
    from metadp_deploy.data import EpisodeStore

    out = tmp_path / "s"
    EpisodeStore(out, create=True)
    (out / MANIFEST).write_text(json.dumps({"failed": {episode_name("peg-insertion", 0, 0): "earlier run"}}))
    report = generate_demos(DemoConfig(task="peg-insertion", out=out, episodes=1), progress=False)
    assert report.failed_before == 1 and report.written == 1
    assert EpisodeStore(out).names() == [episode_name("peg-insertion", 0, 1)]  # index 0 was skipped


def test_config_and_cli_errors(tmp_path: Path) -> None:
    from metadp_deploy import cli

    with pytest.raises(ValueError, match="unknown task"):
        DemoConfig(task="nope", out=tmp_path, episodes=1)
    with pytest.raises(ValueError, match="defined for 'sim-panda'"):
        DemoConfig(task="open-drawer", robot="sim-ur3", out=tmp_path, episodes=1)
    with pytest.raises(ValueError, match="episodes"):
        DemoConfig(task="open-drawer", out=tmp_path, episodes=0)
    bad_variation = ["sim-demos", "--task", "open-drawer", "--episodes", "1", "--out", str(tmp_path / "d")]
    assert cli.main([*bad_variation, "--variation", "7"]) == 1
    assert not (tmp_path / "d").exists()  # nothing was written
    with pytest.raises(SystemExit):
        cli.main(["sim-demos", "--task", "fold", "--episodes", "1", "--out", str(tmp_path / "e")])


def test_grasp_jitter_offsets_the_grasp_and_the_expert_corrects_it() -> None:
    """With ``grasp_jitter`` the expert grasps off-centre (seeded per scene, inside the disc); the peg stays
    off-centre in the hand along the fingers' sliding axis, and the placement still succeeds."""
    from metadp_deploy.sim.env import TwinEnv, execute_keypose
    from metadp_deploy.sim.world import pose_to_matrix

    with TwinEnv("peg-insertion") as env:
        task = env.task
        env.reset(seed=4)
        assert np.array_equal(task.grasp_offset(), np.zeros(2))  # off by default
        task.grasp_jitter = 0.008
        offsets = []
        for seed in (4, 5):
            env.reset(seed=seed)
            offsets.append(task.grasp_offset())
        assert np.array_equal(task.grasp_offset(), offsets[1])  # a function of the scene
        assert not np.allclose(offsets[0], offsets[1])
        assert all(0 < np.linalg.norm(o) <= 0.008 for o in offsets)
        env.reset(seed=6)
        offset = task.grasp_offset()
        in_hand = None
        for kp in task.expert():
            execute_keypose(env.robot, kp, lambda state: None)
            if kp.label == "raise":
                T_tcp = task.plant.fk(task.plant.joint_positions())
                T_peg = pose_to_matrix(task.world.body_pose(task.bodies["peg"]))
                in_hand = T_peg[:3, 3] - T_tcp[:3, 3]
        assert in_hand is not None
        # the fingers close along the world y axis at yaw 0: x stays off by the jitter, y is centred
        assert abs(in_hand[0] + offset[0]) < 1e-3 and abs(in_hand[1]) < abs(offset[1]) + 2e-3
        assert task.success()
    task.grasp_jitter = -1.0
    with pytest.raises(ValueError, match="grasp_jitter"):
        task.grasp_offset()


def test_jittered_demonstrations_name_their_perturbed_stages_and_training_leaves_them_out(
    tmp_path: Path,
) -> None:
    """A jittered expert's episode records its offset and, as ``perturbed_labels``, the approach and the
    grasp, whose targets show the offset; the dataset samples only the stages that correct for it."""
    pytest.importorskip("torch")
    from metadp_deploy.data import EpisodeStore
    from metadp_deploy.data.dataset import DatasetConfig, KeyposeDataset

    out = tmp_path / "peg"
    for seed, jitter in ((0, 0.0), (1, 0.008)):
        cfg = DemoConfig(task="peg-insertion", out=out, episodes=1, seed=seed, grasp_jitter=jitter)
        assert generate_demos(cfg, progress=False).written == 1
    store = EpisodeStore(out)
    centred = store.read(episode_name("peg-insertion", 0, 0)).metadata
    jittered = store.read(episode_name("peg-insertion", 1, 0)).metadata
    assert "perturbed_labels" not in centred and "grasp_offset_m" not in centred
    assert jittered["perturbed_labels"] == ["pre-grasp", "grasp"]
    assert 0 < np.linalg.norm(jittered["grasp_offset_m"]) <= 0.008
    ds = KeyposeDataset(out)
    labels = [(ds.locate(i)[0][-10:], ds[i]["meta_label"]) for i in range(len(ds))]
    assert len(ds) == 5 + 3 and labels[5:] == [
        ("-s1-000000", "raise"), ("-s1-000000", "pre-release"), ("-s1-000000", "release")
    ]  # fmt: skip
    assert len(KeyposeDataset(out, DatasetConfig(perturbed="keep"))) == 10


def test_grasp_jitter_is_validated(tmp_path: Path) -> None:
    from metadp_deploy import cli

    with pytest.raises(ValueError, match="grasp_jitter"):
        DemoConfig(task="peg-insertion", out=tmp_path, episodes=1, grasp_jitter=0.05)
    args = ["sim-demos", "--task", "peg-insertion", "--episodes", "1", "--out", str(tmp_path / "x")]
    assert cli.main([*args, "--grasp-jitter", "25"]) == 2
    assert cli.main([*args, "--grasp-jitter", "nan"]) == 2
    assert not (tmp_path / "x").exists()
