"""The twin's demo generator writes stores that the data layer validates and serves as training batches."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from torch.utils.data import DataLoader

from metadp_deploy.data import EpisodeStore

pytest.importorskip("pybullet")

pytestmark = pytest.mark.sim


def test_twin_demos_to_training_batches(tmp_path: Path) -> None:
    from metadp_deploy.commands.data import check_store
    from metadp_deploy.data.dataset import DatasetConfig, EpisodeChunkSampler, KeyposeDataset, collate
    from metadp_deploy.sim.demos import DemoConfig, generate_demos

    out = tmp_path / "twin"
    generate_demos(DemoConfig(task="peg-insertion", out=out, episodes=1), progress=False)
    store = EpisodeStore(out)
    assert len(store.names()) == 1
    assert check_store(out, progress=False) == []
    ep = store.read(store.names()[0])
    assert ep.labels == ("pre-grasp", "grasp", "raise", "pre-release", "release")
    ds = KeyposeDataset(store, DatasetConfig(image_size=256, augment=True))  # 640x480 frames, centre crop
    loader = DataLoader(ds, batch_sampler=EpisodeChunkSampler(ds, 1, chunk_size=5), collate_fn=collate)
    batch = next(iter(loader))
    assert batch["rgb"].shape == (5, len(ds.camera_names), 3, 256, 256)
    assert batch["meta_label"] == list(ep.labels)
    pcd = batch["pcd"].numpy()
    valid = np.isfinite(pcd[:, :, 0])
    assert valid.mean() > 0.5  # the twin's depth back-projects to real geometry
    z = pcd[:, :, 2][valid]
    assert -0.2 < np.median(z) < 1.0  # metres, the table scene around the robot base
