"""Demonstration data: episode store, keypose discovery, meta-manipulation labels, dataset, importers.

Public API (stable; see ``data/README.md`` for the on-disk format)::

    from metadp_deploy.data import Episode, CameraStream, EpisodeStore

    ep = Episode(name="peg-0001", task="peg-insertion", variation=0,
                 instructions=("insert the peg into the hole",), robot="ur3",
                 timestamps=t, ee_pose=poses, gripper_open=g, gripper_width=w,
                 joint_positions=q, joint_velocities=qd,
                 keyframes=discover_keyposes(g, qd), image_frames=frames_with_images,
                 cameras=(CameraStream("front", K, T_world_cam, rgb, depth, depth_scale=0.001),))
    ep = label_episode(ep)                       # stage labels from meta_labels.toml
    store = EpisodeStore("demos/peg", create=True)
    store.write(ep)                              # atomic: temp folder + rename
    store.names(); store.exists("peg-0001"); store.read("peg-0001"); store.open("peg-0001")  # lazy

    from metadp_deploy.data.dataset import KeyposeDataset, DatasetConfig, collate   # needs torch

Modules: :mod:`.episode` (the in-memory episode), :mod:`.store` (Zarr v3 store), :mod:`.keyposes`
(``discover_keyposes``), :mod:`.labels` (vocabulary + schedules), :mod:`.bounds` (workspace bounds),
:mod:`.dataset` (torch dataset; imported on demand), :mod:`.importers` (3D Diffuser Actor ``.dat``, raw
RLBench/PerAct folders).
"""

from metadp_deploy.data.bounds import WorkspaceBounds, compute_workspace_bounds
from metadp_deploy.data.episode import CameraStream, Episode, EpisodeError
from metadp_deploy.data.keyposes import discover_keyposes
from metadp_deploy.data.labels import LabelError, LabelSchedule, MetaLabels, label_episode, load_meta_labels
from metadp_deploy.data.store import SCHEMA_VERSION, CameraInfo, EpisodeReader, EpisodeStore, StoreError

__all__ = [
    "SCHEMA_VERSION",
    "CameraInfo",
    "CameraStream",
    "Episode",
    "EpisodeError",
    "EpisodeReader",
    "EpisodeStore",
    "LabelError",
    "LabelSchedule",
    "MetaLabels",
    "StoreError",
    "WorkspaceBounds",
    "compute_workspace_bounds",
    "discover_keyposes",
    "label_episode",
    "load_meta_labels",
]
