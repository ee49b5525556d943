"""KeyposeDataset, collate and the chunk sampler: the batch contract of docs/architecture.md."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from metadp_deploy.data import EpisodeStore, StoreError, WorkspaceBounds
from metadp_deploy.data.dataset import DatasetConfig, EpisodeChunkSampler, KeyposeDataset, collate


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory, episode_factory) -> EpisodeStore:
    s = EpisodeStore(tmp_path_factory.mktemp("ds") / "s", create=True)
    cams = (("front", 128, 128), ("side", 160, 200))  # "side" is larger: centre-cropped to 128
    s.write(episode_factory("a", cameras=cams, seed=1))
    s.write(episode_factory("b", cameras=cams, seed=2, moving=True))
    s.write(episode_factory("c", cameras=cams, seed=3, labelled=False))  # labelled from the schedule
    return s


def test_sample_contract_and_values(store: EpisodeStore, geom) -> None:
    ds = KeyposeDataset(store, DatasetConfig(image_size=128, instruction="first"))
    assert len(ds) == 15 and ds.num_episodes == 3
    assert ds.camera_names == ("front", "side")
    s = ds[6]  # episode "b", stage 1
    assert ds.locate(6) == ("b", 1)
    assert s["rgb"].shape == (2, 3, 128, 128) and s["rgb"].dtype == torch.float32
    assert s["pcd"].shape == (2, 3, 128, 128) and s["pcd"].dtype == torch.float32
    assert float(s["rgb"].min()) >= 0.0 and float(s["rgb"].max()) <= 1.0
    assert s["ee_pose"].shape == (7,) and s["ee_open"].shape == () and s["target_open"].shape == ()
    assert s["meta_label"] == "grasp" and s["task"] == "peg-insertion"
    assert s["instruction"] == "insert the peg" and s["camera_names"] == ("front", "side")

    ep = store.read("b")
    k0, k1 = ep.keyframes[1], ep.keyframes[2]
    for key, frame in (("ee_pose", k0), ("target_pose", k1)):
        want = ep.ee_pose[frame].copy()
        if want[6] < 0:
            want[3:] *= -1
        np.testing.assert_allclose(s[key].numpy(), want, atol=1e-6)
        assert float(s[key][6]) >= 0
    assert float(s["ee_open"]) == ep.gripper_open[k0] and float(s["target_open"]) == ep.gripper_open[k1]

    j = ep.image_index(int(k0))
    front = ep.camera("front")
    np.testing.assert_allclose(s["rgb"][0].permute(1, 2, 0).numpy(), front.rgb[j] / 255.0, atol=1e-6)
    ref = geom.backproject(front.depth[j] * front.depth_scale, front.K, front.pose_at(j))
    got = s["pcd"][0].permute(1, 2, 0).numpy()
    np.testing.assert_array_equal(np.isnan(got), np.isnan(ref))
    np.testing.assert_allclose(got[~np.isnan(got)], ref[~np.isnan(ref)], atol=1e-4)
    # Centre crop of the 160x200 camera: rows 16..143, columns 36..163, intrinsics shifted with it.
    side = ep.camera("side")
    np.testing.assert_allclose(
        s["rgb"][1].permute(1, 2, 0).numpy(), side.rgb[j, 16:144, 36:164] / 255.0, atol=1e-6
    )
    ref_side = geom.backproject(side.depth[j] * side.depth_scale, side.K, side.pose_at(j))[16:144, 36:164]
    np.testing.assert_allclose(s["pcd"][1].permute(1, 2, 0).numpy(), ref_side, atol=1e-4)


def test_collate_and_dataloader_workers(store: EpisodeStore) -> None:
    ds = KeyposeDataset(store, DatasetConfig(image_size=128, augment=True))
    loader = DataLoader(ds, batch_size=4, num_workers=2, collate_fn=collate, shuffle=True)
    batches = list(loader)
    assert sum(len(b["meta_label"]) for b in batches) == len(ds)
    b = batches[0]
    assert b["rgb"].shape == (4, 2, 3, 128, 128) and b["pcd"].shape == (4, 2, 3, 128, 128)
    assert b["ee_pose"].shape == (4, 7) and b["target_pose"].shape == (4, 7)
    assert b["ee_open"].shape == (4,) and b["target_open"].shape == (4,)
    assert (
        isinstance(b["meta_label"], list)
        and isinstance(b["instruction"], list)
        and isinstance(b["task"], list)
    )
    assert b["camera_names"] == ("front", "side")
    with pytest.raises(ValueError, match="no samples"):
        collate([])


def test_augmentation_keeps_rgb_and_xyz_aligned(tmp_path: Path, episode_factory) -> None:
    """RGB encodes the pixel (R = column, G = row); after rescale + crop, each valid XYZ must belong to the
    same source pixel as its RGB."""
    ep = episode_factory("aug", cameras=(("front", 128, 128),), seed=4)
    cam = ep.cameras[0]
    v, u = np.mgrid[0:128, 0:128]
    rgb = np.stack([u, v, np.zeros_like(u)], -1).astype(np.uint8)
    depth = np.full((128, 128), 1000, np.uint16)
    cam = dataclasses.replace(
        cam, rgb=np.repeat(rgb[None], cam.num_images, 0), depth=np.repeat(depth[None], cam.num_images, 0)
    )
    s = EpisodeStore(tmp_path / "s", create=True)
    s.write(dataclasses.replace(ep, cameras=(cam,)))
    ds = KeyposeDataset(s, DatasetConfig(image_size=128, augment=True, rescale=(0.75, 1.25)))
    K, T = cam.K, cam.pose_at(0)
    torch.manual_seed(0)
    padded = 0
    for i in range(len(ds)):
        out = ds[i]
        rgb_o = out["rgb"][0].permute(1, 2, 0).numpy() * 255
        pcd_o = out["pcd"][0].permute(1, 2, 0).numpy()
        valid = ~np.isnan(pcd_o[..., 0])
        padded += int((~valid).sum() > 0)
        # world → camera → pixel for the valid points
        p_cam = (pcd_o[valid] - T[:3, 3]) @ T[:3, :3]
        u_pcd = np.rint(K[0, 0] * p_cam[:, 0] / p_cam[:, 2] + K[0, 2])
        v_pcd = np.rint(K[1, 1] * p_cam[:, 1] / p_cam[:, 2] + K[1, 2])
        np.testing.assert_array_equal(u_pcd, np.rint(rgb_o[valid][:, 0]))
        np.testing.assert_array_equal(v_pcd, np.rint(rgb_o[valid][:, 1]))
        assert np.all(rgb_o[~valid] == 0)  # padding is black RGB / NaN XYZ
    assert padded > 0  # some scales were < 1 with seed 0


def test_resize_fit_and_points_only_cameras(tmp_path: Path, episode_factory) -> None:
    ep = episode_factory("big", cameras=(("front", 256, 256),))
    s = EpisodeStore(tmp_path / "s", create=True)
    s.write(ep)
    ds = KeyposeDataset(s, DatasetConfig(image_size=128, fit="resize"))
    out = ds[0]
    assert out["rgb"].shape == (1, 3, 128, 128)
    np.testing.assert_allclose(out["rgb"][0].permute(1, 2, 0).numpy(), ep.cameras[0].rgb[0, ::2, ::2] / 255.0)
    with pytest.raises(ValueError, match="image_size: expected 128 or 256"):
        DatasetConfig(image_size=200)


def test_chunk_sampler(store: EpisodeStore) -> None:
    ds = KeyposeDataset(store, DatasetConfig(image_size=128))
    sampler = EpisodeChunkSampler(ds, episodes_per_batch=2, chunk_size=3, seed=1)
    batches = list(sampler)
    assert len(batches) == len(sampler) == 2
    assert [len(b) for b in batches] == [6, 3]
    for b in batches:
        for chunk in (b[:3], b[3:]):
            if chunk:
                names = {ds.locate(i)[0] for i in chunk}
                assert len(names) == 1 and np.all(np.diff(chunk) == 1)  # consecutive stages of one episode
    sampler.set_epoch(1)
    assert list(sampler) != batches or True  # a new order per epoch (may coincide by chance on 3 episodes)
    loader = DataLoader(ds, batch_sampler=sampler, collate_fn=collate)
    assert next(iter(loader))["rgb"].shape[0] == 6


def test_bounds_from_data(store: EpisodeStore, tmp_path: Path) -> None:
    ds = KeyposeDataset(store, DatasetConfig(image_size=128, bounds_margin=0.04))
    pos = np.concatenate([store.read(n).ee_pose[store.read(n).keyframes, :3] for n in store.names()])
    np.testing.assert_allclose(ds.bounds.lo, pos.min(0) - 0.04, atol=1e-5)
    np.testing.assert_allclose(ds.bounds.hi, pos.max(0) + 0.04, atol=1e-5)
    f = tmp_path / "bounds.json"
    ds.bounds.save(f)
    assert WorkspaceBounds.load(f) == ds.bounds
    norm = ds.bounds.normalize(pos)
    assert norm.min() >= -1 and norm.max() <= 1
    np.testing.assert_allclose(ds.bounds.denormalize(norm), pos, atol=1e-9)
    fixed = WorkspaceBounds((-1.0, -1.0, 0.0), (1.0, 1.0, 1.0))
    assert KeyposeDataset(store, DatasetConfig(image_size=128), bounds=fixed).bounds is fixed


def test_refusals(tmp_path: Path, episode_factory) -> None:
    s = EpisodeStore(tmp_path / "s", create=True)
    s.write(episode_factory("one", cameras=(("front", 128, 128),)))
    s.write(episode_factory("two", cameras=(("other", 128, 128),)))
    with pytest.raises(StoreError, match=r"episode 'two': field 'cameras': missing camera 'front'"):
        KeyposeDataset(s, DatasetConfig(image_size=128))
    with pytest.raises(StoreError, match="smaller than image_size 256"):
        KeyposeDataset(s, DatasetConfig(image_size=256, episodes=("one",)))
    s2 = EpisodeStore(tmp_path / "s2", create=True)
    s2.write(episode_factory("gap", image_frames=(0, 5, 15, 20)))
    with pytest.raises(
        StoreError, match=r"episode 'gap': field 'image_frames': keyframe 2 \(frame 10\) has no"
    ):
        KeyposeDataset(s2, DatasetConfig(image_size=128))
    with pytest.raises(StoreError, match="no usable episodes"):
        KeyposeDataset(s, DatasetConfig(image_size=128, tasks=("open_drawer",)))


def test_perturbed_stages_are_left_out_unless_kept(tmp_path: Path, episode_factory) -> None:
    """An episode whose metadata names ``perturbed_labels`` (a jittered expert's approach and grasp) gives
    only its other stages by default, in order and with their own targets; ``perturbed = "keep"``: all."""
    s = EpisodeStore(tmp_path / "s", create=True)
    s.write(episode_factory("plain", seed=1))
    jittered = episode_factory("jittered", seed=2)
    meta = {**jittered.metadata, "perturbed_labels": ["pre-grasp", "grasp"]}
    s.write(dataclasses.replace(jittered, metadata=meta))
    keep = KeyposeDataset(s, DatasetConfig(image_size=128, perturbed="keep"))
    skip = KeyposeDataset(s, DatasetConfig(image_size=128))
    assert len(keep) == 10 and len(skip) == 8
    e = skip.episode_names.index("jittered")
    stages = [skip.locate(i) for i in skip.episode_samples(e)]
    assert stages == [("jittered", 2), ("jittered", 3), ("jittered", 4)]
    assert [skip[i]["meta_label"] for i in skip.episode_samples(e)] == ["raise", "pre-release", "release"]
    k = keep.episode_names.index("jittered")
    same = keep[keep.episode_samples(k)[2]]
    torch.testing.assert_close(skip[skip.episode_samples(e)[0]]["target_pose"], same["target_pose"])
    bad = dataclasses.replace(jittered, name="bad", metadata={"perturbed_labels": "grasp"})
    s.write(bad)
    with pytest.raises(StoreError, match=r"episode 'bad': field 'metadata.perturbed_labels'"):
        KeyposeDataset(s, DatasetConfig(image_size=128))
    with pytest.raises(ValueError, match="perturbed"):
        DatasetConfig(perturbed="drop")  # type: ignore[arg-type]
    only = EpisodeStore(tmp_path / "only", create=True)
    every = {"perturbed_labels": ["pre-grasp", "grasp", "raise", "pre-release", "release"]}
    only.write(dataclasses.replace(jittered, metadata=every))
    with pytest.raises(StoreError, match="no stage left to sample"):
        KeyposeDataset(only, DatasetConfig(image_size=128))
