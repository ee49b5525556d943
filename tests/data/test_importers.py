"""Importers: 3D Diffuser Actor .dat files and raw RLBench folders, generated here in those layouts."""

from __future__ import annotations

import os
import pickle
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import torch

from metadp_deploy.data import EpisodeStore, LabelError
from metadp_deploy.data.dataset import DatasetConfig, KeyposeDataset
from metadp_deploy.data.importers import DataImportError, import_diffuser_actor, import_rlbench
from metadp_deploy.data.importers._pickle import UnsafePickleError, restricted_loads
from metadp_deploy.data.importers.diffuser_actor import episode_from_dat

blosc = pytest.importorskip("blosc")  # the package 3D Diffuser Actor writes .dat files with (dev extra)


# ---- 3D Diffuser Actor .dat --------------------------------------------------------------------------

DAT_CAMS = ("front", "wrist", "left_shoulder", "right_shoulder")  # packaging order, as in item 3's keys


def _pose(i: int) -> list[float]:
    a = 0.3 * i
    return [
        0.2 + 0.05 * i,
        -0.1 + 0.02 * i,
        0.9 + 0.01 * i,
        0.0,
        0.0,
        float(np.sin(a / 2)),
        float(np.cos(a / 2)),
    ]


def write_dat(path: Path, num_keyframes: int = 4, size: int = 128, seed: int = 0) -> dict[str, np.ndarray]:
    """One packaged episode: T = num_keyframes - 1 observations, exactly as package_rlbench.py lays it out."""
    rng = np.random.default_rng(seed)
    t = num_keyframes - 1
    ncam = len(DAT_CAMS)
    rgb_u8 = rng.integers(0, 256, (t, ncam, 3, size, size), dtype=np.uint8)
    xyz = rng.normal(size=(t, ncam, 3, size, size)).astype(np.float32)
    states = np.stack([rgb_u8.astype(np.float32) / 255.0 * 2 - 1, xyz], axis=2)  # (T, ncam, 2, 3, H, W)
    opens = [1.0, 1.0, 0.0, 0.0, 1.0, 1.0, 0.0, 1.0][:num_keyframes]
    poses = [[*_pose(i), opens[i]] for i in range(num_keyframes)]
    item = [
        list(range(t)),
        states,
        [torch.tensor([poses[i + 1]]) for i in range(t)],  # next keypose
        [dict.fromkeys(DAT_CAMS, (10, 20)) for _ in range(t + 1)],
        [torch.tensor([poses[i]]) for i in range(t)],  # current pose
        [torch.tensor([poses[i], poses[i + 1]]) for i in range(t)],  # dense poses (not imported)
    ]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(blosc.compress(pickle.dumps(item)))
    return {"rgb": rgb_u8, "xyz": xyz, "poses": np.asarray(poses)}


def test_import_dat_roundtrip_and_dataset(tmp_path: Path) -> None:
    src = tmp_path / "packaged"
    truth = write_dat(src / "open_drawer+2" / "ep0.dat", num_keyframes=4)
    write_dat(src / "open_drawer+2" / "ep1.dat", num_keyframes=4, seed=1)
    store = EpisodeStore(tmp_path / "store", create=True)
    report = import_diffuser_actor(
        src, store, progress=False, instructions={"open_drawer": {"2": ["open the top drawer"]}}
    )
    assert report.written == ["open_drawer+2-ep0", "open_drawer+2-ep1"] and not report.refused
    ep = store.read("open_drawer+2-ep0")
    assert ep.task == "open_drawer" and ep.variation == 2 and ep.robot == "panda"
    assert ep.instructions == ("open the top drawer",)
    assert ep.camera_names == DAT_CAMS and ep.is_keyframe_only
    assert ep.labels == ("pre-grasp", "grasp", "pull")
    np.testing.assert_array_equal(ep.keyframes, [0, 1, 2, 3])
    np.testing.assert_array_equal(ep.image_frames, [0, 1, 2])
    np.testing.assert_allclose(ep.ee_pose, truth["poses"][:, :7], atol=1e-6)
    np.testing.assert_array_equal(ep.gripper_open, truth["poses"][:, 7])
    for c, cam in enumerate(DAT_CAMS):
        s = ep.camera(cam)
        np.testing.assert_array_equal(
            s.rgb, truth["rgb"][:, c].transpose(0, 2, 3, 1)
        )  # lossless back to uint8
        np.testing.assert_array_equal(s.points, truth["xyz"][:, c].transpose(0, 2, 3, 1))
        assert s.depth is None and np.all(np.isnan(s.K))
    ds = KeyposeDataset(store, DatasetConfig(image_size=128, cameras=("left_shoulder", "front")))
    sample = ds[1]
    assert sample["meta_label"] == "grasp" and sample["camera_names"] == ("left_shoulder", "front")
    np.testing.assert_array_equal(sample["pcd"][1].numpy(), truth["xyz"][1, 0])
    # Resume: a second run writes nothing new.
    again = import_diffuser_actor(src, store, progress=False)
    assert again.written == [] and len(again.skipped_existing) == 2


def test_dat_refusals_leave_no_output(tmp_path: Path) -> None:
    src = tmp_path / "packaged"
    write_dat(src / "close_jar+0" / "ep0.dat", num_keyframes=4)  # close_jar needs 5 stages: refused
    trunc = src / "close_jar+0" / "ep1.dat"
    write_dat(trunc, num_keyframes=6)
    trunc.write_bytes(trunc.read_bytes()[:500])
    write_dat(src / "close_jar+0" / "ep2.dat", num_keyframes=6)  # fits
    write_dat(src / "unknown_task+0" / "ep0.dat", num_keyframes=6)
    store = EpisodeStore(tmp_path / "store", create=True)
    report = import_diffuser_actor(src, store, progress=False)
    assert report.written == ["close_jar+0-ep2"]
    reasons = dict(report.refused)
    assert "expects exactly 5 stages" in reasons[str(src / "close_jar+0" / "ep0.dat")]
    assert str(trunc) in reasons[str(trunc)] and "truncated" in reasons[str(trunc)]
    assert "task 'unknown_task': no label schedule" in reasons[str(src / "unknown_task+0" / "ep0.dat")]
    assert store.names() == ["close_jar+0-ep2"] and store.partial() == []
    with pytest.raises(LabelError, match="expects exactly 5 stages"):
        import_diffuser_actor(src, EpisodeStore(tmp_path / "s2", create=True), progress=False, strict=True)
    with pytest.raises(DataImportError, match="truncated"):
        episode_from_dat(trunc, task="close_jar", variation=0, name="x")


class _Evil:
    def __reduce__(self):  # type: ignore[no-untyped-def]
        return (os.system, ("touch pwned",))


def test_unexpected_class_is_refused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    data = pickle.dumps([1, _Evil()])
    with pytest.raises(UnsafePickleError, match=r"evil.pkl: the pickle names (posix|os)\.system"):
        restricted_loads(data, where="evil.pkl")
    assert not (tmp_path / "pwned").exists()
    bad = tmp_path / "packaged" / "open_drawer+0" / "ep0.dat"
    bad.parent.mkdir(parents=True)
    bad.write_bytes(blosc.compress(data))
    report = import_diffuser_actor(
        tmp_path / "packaged", EpisodeStore(tmp_path / "s", create=True), progress=False
    )
    assert "not an allowed class" in report.refused[0][1] and str(bad) in report.refused[0][1]
    assert not (tmp_path / "pwned").exists()


# ---- raw RLBench folders -------------------------------------------------------------------------------


@pytest.fixture
def rlbench_classes(monkeypatch: pytest.MonkeyPatch):
    """Stand-ins named like RLBench's classes, so that pickles reference ``rlbench.demo.Demo`` etc."""
    demo_mod = types.ModuleType("rlbench.demo")
    obs_mod = types.ModuleType("rlbench.backend.observation")

    class Demo:
        def __init__(self, observations: list, random_seed=None) -> None:  # type: ignore[no-untyped-def]
            self._observations = observations
            self.random_seed = random_seed

    class Observation:
        def __init__(self, **kw) -> None:  # type: ignore[no-untyped-def]
            self.__dict__.update(kw)

    for cls, mod in ((Demo, demo_mod), (Observation, obs_mod)):
        cls.__module__ = mod.__name__
        cls.__qualname__ = cls.__name__
        setattr(mod, cls.__name__, cls)
    monkeypatch.setitem(sys.modules, "rlbench", types.ModuleType("rlbench"))
    monkeypatch.setitem(sys.modules, "rlbench.backend", types.ModuleType("rlbench.backend"))
    monkeypatch.setitem(sys.modules, "rlbench.demo", demo_mod)
    monkeypatch.setitem(sys.modules, "rlbench.backend.observation", obs_mod)
    return types.SimpleNamespace(Demo=Demo, Observation=Observation)


RL_N = 20  # frames; slow at 6 (stop), gripper closes at 11, last 19 → keyframes [0, 6, 11, 19]
RL_NEAR, RL_FAR = 0.1, 3.5


def _rl_camera(cam: str, i: int) -> tuple[np.ndarray, np.ndarray]:
    """RLBench-style intrinsics (negative focal lengths) and camera-to-world extrinsics."""
    f = 110.0
    K = np.array([[-f, 0.0, 64.0], [0.0, -f, 64.0], [0.0, 0.0, 1.0]])
    a = 0.4 if cam == "front" else 0.05 * i  # the wrist camera moves
    c, s = np.cos(a), np.sin(a)
    T = np.eye(4)
    T[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [0.5, 0.1 * (cam == "wrist"), 1.5]
    return K, T


def write_rlbench_episode(
    folder: Path, classes, cams=("front", "wrist"), seed: int = 0
) -> dict[str, np.ndarray]:
    from PIL import Image

    rng = np.random.default_rng(seed)
    qd = np.full((RL_N, 7), 0.5)
    qd[6] = 0.01
    opens = np.ones(RL_N)
    opens[11:] = 0.0
    obs = []
    depths = {c: [] for c in cams}
    for i in range(RL_N):
        misc = {}
        for cam in cams:
            K, T = _rl_camera(cam, i)
            misc.update({f"{cam}_camera_intrinsics": K, f"{cam}_camera_extrinsics": T,
                         f"{cam}_camera_near": RL_NEAR, f"{cam}_camera_far": RL_FAR})  # fmt: skip
        q = np.array([0, 0, np.sin(0.05 * i), np.cos(0.05 * i)])
        obs.append(
            classes.Observation(
                gripper_pose=np.array([0.3, 0.0, 1.0 - 0.01 * i, *q]),
                gripper_open=float(opens[i]),
                joint_velocities=qd[i].copy(),
                joint_positions=np.full(7, 0.1 * i),
                misc=misc,
                front_rgb=None,
                task_low_dim_state=rng.normal(size=5),
            )
        )
    folder.mkdir(parents=True)
    (folder / "low_dim_obs.pkl").write_bytes(
        pickle.dumps(classes.Demo(obs, random_seed=("MT19937", np.zeros(3))))
    )
    (folder / "variation_descriptions.pkl").write_bytes(
        pickle.dumps(["open the middle drawer", "grip the handle"])
    )
    for cam in cams:
        (folder / f"{cam}_rgb").mkdir()
        (folder / f"{cam}_depth").mkdir()
        for i in range(RL_N):
            Image.fromarray(rng.integers(0, 256, (128, 128, 3), dtype=np.uint8)).save(
                folder / f"{cam}_rgb" / f"{i}.png"
            )
            depth = 0.9 + 0.5 * rng.random((128, 128))
            v = np.rint((depth - RL_NEAR) / (RL_FAR - RL_NEAR) * (2**24 - 1)).astype(np.uint32)
            packed = np.stack([(v >> 16) & 255, (v >> 8) & 255, v & 255], -1).astype(np.uint8)
            Image.fromarray(packed).save(folder / f"{cam}_depth" / f"{i}.png")
            depths[cam].append(RL_NEAR + v / (2**24 - 1) * (RL_FAR - RL_NEAR))
    return {cam: np.asarray(d) for cam, d in depths.items()}


def _pyrep_pointcloud(depth: np.ndarray, K: np.ndarray, T: np.ndarray) -> np.ndarray:
    """PyRep's VisionSensor.pointcloud_from_depth_and_camera_params, written out with NumPy."""
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w]
    pc = np.stack([u * depth, v * depth, depth, np.ones_like(depth)], -1).reshape(-1, 4)
    R, C = T[:3, :3], T[:3, 3:]
    ext = np.concatenate([R.T, -R.T @ C], 1)
    proj = np.concatenate([K @ ext, [[0, 0, 0, 1]]], 0)
    return (pc @ np.linalg.inv(proj).T)[:, :3].reshape(h, w, 3)


def test_import_rlbench_folder(tmp_path: Path, rlbench_classes) -> None:
    ep_dir = tmp_path / "raw" / "open_drawer" / "variation1" / "episodes" / "episode0"
    depths = write_rlbench_episode(ep_dir, rlbench_classes)
    store = EpisodeStore(tmp_path / "store", create=True)
    report = import_rlbench(tmp_path / "raw", store, progress=False)
    assert report.written == ["open_drawer+1-ep0"], report.refused
    ep = store.read("open_drawer+1-ep0")
    np.testing.assert_array_equal(ep.keyframes, [0, 6, 11, 19])
    np.testing.assert_array_equal(ep.image_frames, [0, 6, 11, 19])
    assert ep.labels == ("pre-grasp", "grasp", "pull")
    assert ep.instructions == ("open the middle drawer", "grip the handle")
    assert ep.num_frames == RL_N and ep.joint_velocities.shape == (RL_N, 7)
    assert not ep.camera("front").moving and ep.camera("wrist").moving
    assert ep.camera("front").K[0, 0] > 0  # converted to the OpenCV form
    ds = KeyposeDataset(store, DatasetConfig(image_size=128))
    for n, frame in enumerate((0, 6, 11)):
        s = ds[n]
        for c, cam in enumerate(ds.camera_names):
            K, T = _rl_camera(cam, frame)
            ref = _pyrep_pointcloud(depths[cam][frame], K, T)
            np.testing.assert_allclose(s["pcd"][c].permute(1, 2, 0).numpy(), ref, atol=2e-4)
    # Resume.
    assert import_rlbench(tmp_path / "raw", store, progress=False).skipped_existing == ["open_drawer+1-ep0"]


def test_rlbench_refusals(tmp_path: Path, rlbench_classes) -> None:
    base = tmp_path / "raw" / "open_drawer" / "variation0" / "episodes"
    write_rlbench_episode(base / "episode0", rlbench_classes)
    write_rlbench_episode(base / "episode1", rlbench_classes)
    write_rlbench_episode(base / "episode2", rlbench_classes)
    write_rlbench_episode(base / "episode3", rlbench_classes)
    for p in (base / "episode0" / "wrist_depth").iterdir():
        p.unlink()
    (base / "episode0" / "wrist_depth").rmdir()
    (base / "episode1" / "front_rgb" / "7.png").unlink()
    (base / "episode2" / "low_dim_obs.pkl").write_bytes(pickle.dumps([1, _Evil()]))
    lowdim = base / "episode3" / "low_dim_obs.pkl"
    lowdim.write_bytes(lowdim.read_bytes()[:-40])
    store = EpisodeStore(tmp_path / "store", create=True)
    report = import_rlbench(tmp_path / "raw", store, progress=False)
    assert report.written == []
    reasons = [r for _, r in report.refused]
    assert "wrist_depth" in reasons[0] and "field 'cameras.wrist': missing folder" in reasons[0]
    assert "episode 'open_drawer+0-ep1'" in reasons[1] and "19 images for 20 observations" in reasons[1]
    assert "not an allowed class" in reasons[2]
    assert "truncated" in reasons[3] and str(lowdim) in reasons[3]
    assert store.names() == [] and store.partial() == []
