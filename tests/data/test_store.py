"""Episode validation and the Zarr episode store: round trips, crash safety, bad input."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from metadp_deploy.data import SCHEMA_VERSION, CameraStream, Episode, EpisodeError, EpisodeStore, StoreError


def _same(a: Episode, b: Episode) -> None:
    for f in ("name", "task", "variation", "instructions", "robot", "labels", "metadata"):
        assert getattr(a, f) == getattr(b, f), f
    for f in (
        "timestamps",
        "ee_pose",
        "gripper_open",
        "gripper_width",
        "joint_positions",
        "joint_velocities",
        "keyframes",
        "image_frames",
    ):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
        assert getattr(a, f).dtype == getattr(b, f).dtype, f
    assert a.camera_names == b.camera_names
    for ca, cb in zip(a.cameras, b.cameras, strict=True):
        np.testing.assert_array_equal(ca.K, cb.K)
        np.testing.assert_array_equal(ca.T_world_cam, cb.T_world_cam)
        np.testing.assert_array_equal(ca.rgb, cb.rgb)
        assert ca.depth_scale == cb.depth_scale
        if ca.depth is None:
            assert cb.depth is None
        else:
            assert cb.depth is not None and ca.depth.dtype == cb.depth.dtype
            np.testing.assert_array_equal(ca.depth, cb.depth)
        if ca.points is not None:
            assert cb.points is not None
            np.testing.assert_array_equal(ca.points, cb.points)


# ---- round trips ------------------------------------------------------------------------------------


def test_dense_roundtrip_uint16_is_lossless(tmp_path: Path, episode_factory) -> None:
    ep = episode_factory("dense-1", cameras=(("front", 128, 128), ("wrist", 96, 120)))
    store = EpisodeStore(tmp_path / "s", create=True)
    store.write(ep)
    assert store.names() == ["dense-1"]
    assert store.exists("dense-1") and "dense-1" in store
    back = store.read("dense-1")
    _same(ep, back)
    assert not back.is_keyframe_only
    assert store.size_on_disk() > 0


def test_float_depth_moving_camera_and_points_roundtrip(tmp_path: Path, episode_factory) -> None:
    ep = episode_factory("f32", depth_dtype="float32", moving=True)
    cam = ep.cameras[0]
    pts = np.random.default_rng(1).normal(size=(cam.num_images, 128, 128, 3)).astype(np.float32)
    points_only = CameraStream(
        "points-cam", np.full((3, 3), np.nan), np.full((4, 4), np.nan), cam.rgb, None, 1.0, pts
    )
    ep = dataclasses.replace(ep, cameras=(cam, points_only))
    store = EpisodeStore(tmp_path / "s", create=True)
    store.write(ep)
    back = store.read("f32")
    _same(ep, back)
    assert back.cameras[0].moving and back.cameras[0].T_world_cam.shape == (cam.num_images, 4, 4)
    reader = store.open("f32")
    rgb, depth, points = reader.image("points-cam", 2)
    assert depth is None and points is not None
    np.testing.assert_array_equal(points, pts[2])
    np.testing.assert_array_equal(rgb, cam.rgb[2])


def test_keyframe_only_episode(tmp_path: Path, episode_factory) -> None:
    ep = episode_factory("kf", num_frames=6, keyframes=(0, 1, 2, 3, 4, 5))
    assert ep.is_keyframe_only
    store = EpisodeStore(tmp_path / "s", create=True)
    store.write(ep)
    _same(ep, store.read("kf"))


def test_lazy_reader_header_and_images(tmp_path: Path, episode_factory) -> None:
    ep = episode_factory("lazy")
    store = EpisodeStore(tmp_path / "s", create=True)
    store.write(ep)
    r = store.open("lazy")
    assert r.header.labels == ep.labels and r.camera_names == ("front",)
    info = r.camera("front")
    assert info.image_size == (128, 128) and info.num_images == 6 and info.depth_dtype == "uint16"
    rgb, depth, _ = r.image("front", 4)
    np.testing.assert_array_equal(rgb, ep.cameras[0].rgb[4])
    np.testing.assert_array_equal(depth, ep.cameras[0].depth[4])
    with pytest.raises(IndexError, match="out of range"):
        r.image("front", 6)
    with pytest.raises(KeyError, match="no camera 'side'"):
        r.camera("side")


# ---- crash safety and resume ---------------------------------------------------------------------------


def test_failed_write_leaves_nothing_and_existing_is_kept(
    tmp_path: Path, episode_factory, monkeypatch
) -> None:
    store = EpisodeStore(tmp_path / "s", create=True)
    store.write(episode_factory("a"))
    with pytest.raises(FileExistsError, match="exists"):
        store.write(episode_factory("a", seed=5))
    import metadp_deploy.data.store as store_mod

    real = store_mod._write_group

    def crash(path: Path, ep: Episode) -> None:
        real(path, ep)
        raise RuntimeError("power cut")

    monkeypatch.setattr(store_mod, "_write_group", crash)
    with pytest.raises(RuntimeError, match="power cut"):
        store.write(episode_factory("b"))
    with pytest.raises(RuntimeError, match="power cut"):
        store.write(episode_factory("a", seed=5), overwrite=True)
    assert store.names() == ["a"] and store.partial() == []
    _same(store.read("a"), episode_factory("a"))  # the old episode is intact
    monkeypatch.setattr(store_mod, "_write_group", real)
    store.write(episode_factory("a", seed=5), overwrite=True)
    _same(store.read("a"), episode_factory("a", seed=5))


def test_killed_writer_leaves_only_complete_episodes(tmp_path: Path) -> None:
    """A writer process killed with SIGKILL mid-run: readers see only whole episodes; re-running resumes."""
    root = tmp_path / "s"
    script = textwrap.dedent(
        f"""
        import sys
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        from conftest import make_episode
        from metadp_deploy.data import EpisodeStore
        store = EpisodeStore({str(root)!r}, create=True)
        for i in range(8):
            name = f"ep{{i:03d}}"
            if not store.exists(name):
                store.write(make_episode(name, cameras=(("front", 96, 96), ("side", 64, 80)), seed=i))
            print(name, flush=True)
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        for i in range(3):
            line = proc.stdout.readline()
            assert line.startswith(f"ep{i:03d}"), line
        os.kill(proc.pid, signal.SIGKILL)  # while it writes episode 3 (or 4)
    finally:
        proc.wait(timeout=30)
    store = EpisodeStore(root)
    names = store.names()
    assert 3 <= len(names) < 8
    for name in names:
        store.read(name)  # every listed episode is whole
    assert len(store.partial()) <= 1
    store.clean_partial()
    assert store.partial() == []
    # Resume: a second run writes only the missing episodes.
    out = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=300, check=True
    )
    assert out.stdout.count("\n") == 8
    assert len(EpisodeStore(root).names()) == 8


def test_leftover_tmp_folder_is_ignored_and_cleaned(tmp_path: Path, episode_factory) -> None:
    import metadp_deploy.data.store as store_mod

    store = EpisodeStore(tmp_path / "s", create=True)
    store_mod._write_group(tmp_path / "s" / ".tmp-half-1234", episode_factory("half"))
    assert store.names() == [] and store.partial() == [".tmp-half-1234"]
    assert store.clean_partial() == 1 and not (tmp_path / "s" / ".tmp-half-1234").exists()


# ---- bad input -----------------------------------------------------------------------------------------


def test_store_open_errors(tmp_path: Path) -> None:
    with pytest.raises(StoreError, match="does not exist"):
        EpisodeStore(tmp_path / "missing")
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "file").write_text("x")
    with pytest.raises(StoreError, match="non-empty folder"):
        EpisodeStore(tmp_path / "junk", create=True)
    s = EpisodeStore(tmp_path / "s", create=True)
    with pytest.raises(StoreError, match="'nope': not found"):
        s.read("nope")
    meta = tmp_path / "s" / "zarr.json"
    doc = json.loads(meta.read_text())
    doc["attributes"]["metadp_deploy"]["schema_version"] = 99
    meta.write_text(json.dumps(doc))
    with pytest.raises(StoreError, match="schema_version': expected 1, got 99"):
        EpisodeStore(tmp_path / "s")


def _stored(tmp_path: Path, ep: Episode) -> tuple[EpisodeStore, Path]:
    store = EpisodeStore(tmp_path / "s", create=True)
    return store, store.write(ep)


def test_unknown_episode_version(tmp_path: Path, episode_factory) -> None:
    store, folder = _stored(tmp_path, episode_factory("v"))
    doc = json.loads((folder / "zarr.json").read_text())
    doc["attributes"]["schema_version"] = SCHEMA_VERSION + 1
    (folder / "zarr.json").write_text(json.dumps(doc))
    with pytest.raises(StoreError, match=r"episode 'v': field 'schema_version': expected 1, got 2"):
        store.read("v")


def test_missing_array_names_episode_and_field(tmp_path: Path, episode_factory) -> None:
    store, folder = _stored(tmp_path, episode_factory("m"))
    shutil.rmtree(folder / "frames" / "ee_pose")
    with pytest.raises(StoreError, match=r"episode 'm': field 'frames/ee_pose': missing"):
        store.read("m")


def test_ill_shaped_array_names_episode_and_field(tmp_path: Path, episode_factory) -> None:
    import zarr

    store, folder = _stored(tmp_path, episode_factory("shape"))
    g = zarr.open_group(str(folder), mode="r+")
    g["frames"].create_array("gripper_open", shape=(29,), dtype="float32", overwrite=True)[:] = 1.0
    with pytest.raises(StoreError, match=r"episode 'shape': field 'gripper_open': expected shape \(30,\)"):
        store.read("shape")
    g["cameras/front"].create_array("depth", shape=(6, 128, 128), dtype="float32", overwrite=True)
    with pytest.raises(StoreError, match=r"field 'cameras/front/depth': expected dtype uint16, got float32"):
        store.open("shape")


def test_corrupt_chunk_names_field(tmp_path: Path, episode_factory) -> None:
    store, folder = _stored(tmp_path, episode_factory("c"))
    chunk = next((folder / "cameras" / "front" / "depth").rglob("c/*/*/*"))
    chunk.write_bytes(chunk.read_bytes()[:20])
    r = store.open("c")  # metadata is fine
    with pytest.raises(StoreError, match=r"episode 'c': field 'cameras/front/depth': unreadable"):
        r.load()


def test_episode_validation_messages(episode_factory) -> None:
    ep = episode_factory("bad")
    with pytest.raises(EpisodeError, match=r"episode 'bad': field 'gripper_open': expected shape \(30,\)"):
        dataclasses.replace(ep, gripper_open=np.ones(29))
    q = ep.ee_pose.copy()
    q[7, 3:] *= 1.1
    with pytest.raises(EpisodeError, match="field 'ee_pose': frame 7: quaternion is not unit length"):
        dataclasses.replace(ep, ee_pose=q)
    cam = ep.cameras[0]
    with pytest.raises(EpisodeError, match=r"field 'cameras.front.depth': expected dtype uint16.*got int32"):
        dataclasses.replace(ep, cameras=(dataclasses.replace(cam, depth=cam.depth.astype(np.int32)),))
    with pytest.raises(EpisodeError, match=r"field 'cameras.front.rgb': expected shape \(6, \*, \*, 3\)"):
        dataclasses.replace(ep, cameras=(dataclasses.replace(cam, rgb=cam.rgb[:5]),))
    with pytest.raises(EpisodeError, match=r"field 'cameras.front.depth': expected shape \(6, 128, 128\)"):
        dataclasses.replace(ep, cameras=(dataclasses.replace(cam, depth=cam.depth[:, :64]),))
    with pytest.raises(EpisodeError, match=r"field 'cameras\.front\.depth': missing"):
        dataclasses.replace(ep, cameras=(dataclasses.replace(cam, depth=None),))
    with pytest.raises(EpisodeError, match=r"float32 depth is in metres and needs 1\.0"):
        dataclasses.replace(ep, cameras=(dataclasses.replace(cam, depth=cam.depth.astype(np.float32)),))
    with pytest.raises(EpisodeError, match=r"field 'cameras\.front\.T_world_cam': expected rigid"):
        dataclasses.replace(ep, cameras=(dataclasses.replace(cam, T_world_cam=np.eye(4) * 2),))
    with pytest.raises(EpisodeError, match="field 'keyframes': expected frame indices in"):
        dataclasses.replace(ep, keyframes=[0, 5, 30])
    with pytest.raises(EpisodeError, match="field 'keyframes': expected strictly increasing"):
        dataclasses.replace(ep, keyframes=[0, 5, 5, 10, 15, 20], labels=())
    with pytest.raises(EpisodeError, match="field 'labels': expected one label per stage"):
        dataclasses.replace(ep, labels=("grasp",))
    with pytest.raises(EpisodeError, match=r"field 'gripper_open': expected 0\.0 or 1\.0"):
        dataclasses.replace(ep, gripper_open=np.full(30, 0.5))
    with pytest.raises(EpisodeError, match="field 'cameras': duplicate camera names"):
        dataclasses.replace(ep, cameras=(cam, cam))
    with pytest.raises(EpisodeError, match="field 'metadata': not JSON-serialisable"):
        dataclasses.replace(ep, metadata={"x": object()})
    with pytest.raises(EpisodeError, match="episode name"):
        dataclasses.replace(ep, name="../escape")
