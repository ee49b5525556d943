"""The training dataset: the paper's tuples (k^n, o^n, m^n, g, k^{n+1}) from an episode store.

One sample is one stage of one episode: the observation at keyframe ``n`` (RGB + organized world XYZ per
camera), the current end-effector pose k^n, the stage's meta label m^n, a language instruction g and the
next keypose k^{n+1} as target. Keys and shapes follow the batch contract of ``docs/architecture.md``:

===============  ==============================  =========================================================
key              sample                          meaning
===============  ==============================  =========================================================
``rgb``          ``(ncam, 3, H, W)`` float32     images of keyframe n, in [0, 1]
``pcd``          ``(ncam, 3, H, W)`` float32     world XYZ per pixel, metres; NaN where depth is invalid
``ee_pose``      ``(7,)`` float32                k^n, ``[x, y, z, qx, qy, qz, qw]``, ``qw >= 0``
``ee_open``      ``()`` float32                  gripper openness at k^n
``meta_label``   ``str``                         m^n
``instruction``  ``str``                         g
``target_pose``  ``(7,)`` float32                k^{n+1}, ``qw >= 0``
``target_open``  ``()`` float32                  gripper openness at k^{n+1}
``task``         ``str``                         task name
``camera_names`` ``tuple[str, ...]``             camera order (the same for the whole dataset)
===============  ==============================  =========================================================

Image handling (``DatasetConfig``): frames larger than ``image_size`` are centre-cropped (``fit="crop"``, the
paper's 256×256 crop of a 640×480 real frame; the intrinsics follow the crop) or resized with nearest
interpolation (``fit="resize"``). ``augment=True`` applies 3D Diffuser Actor's augmentation: one scale
``s ~ U(rescale)`` per sample, nearest resize of RGB and XYZ together, then a random crop back to the image
size (or, for ``s < 1``, padding: black RGB and NaN XYZ, so that no fake geometry is created) with the same
offsets for every camera.

Chunks: :class:`EpisodeChunkSampler` is a batch sampler that draws, per episode, a chunk of consecutive stages
(3D Diffuser Actor: up to 5), ``episodes_per_batch`` episodes per batch.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
from collections.abc import Iterator, Mapping, Sequence
from typing import Any, Literal

import numpy as np
import torch
from numpy.typing import NDArray
from torch.utils.data import Dataset, Sampler

from metadp_deploy.data.bounds import WorkspaceBounds, compute_workspace_bounds
from metadp_deploy.data.labels import LabelError, MetaLabels, load_meta_labels
from metadp_deploy.data.store import EpisodeReader, EpisodeStore, StoreError
from metadp_deploy.observation import CameraImages, ObservationConfig, nearest_index, observation_inputs

__all__ = ["DatasetConfig", "EpisodeChunkSampler", "KeyposeDataset", "collate"]

logger = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class DatasetConfig:
    """Options of :class:`KeyposeDataset` (loadable from TOML with :func:`metadp_deploy.config.from_dict`).

    Attributes:
        cameras: cameras to use, in this order; empty: those of the first episode, in stored order.
        image_size: square model input size, 128 or 256.
        fit: frames larger than ``image_size``: ``"crop"`` (centre crop) or ``"resize"`` (nearest).
        augment: random rescale + crop (training); off for validation.
        rescale: range of the random scale.
        instruction: ``"random"`` (one of the episode's instructions per sample) or ``"first"``.
        tasks: keep only these tasks (empty: all).
        episodes: keep only these episode names (empty: all).
        bounds_margin: metres added around the keypose positions for :attr:`KeyposeDataset.bounds`.
        min_depth: nearest valid depth, metres.
        max_depth: farthest valid depth, metres.
        perturbed: ``"skip"``: leave out the stages an episode's metadata lists in ``perturbed_labels``, the
            stages whose target its expert moved off on purpose (``sim-demos --grasp-jitter`` names
            ``pre-grasp`` and ``grasp``: their targets show the off-centre grasp, not the task). The later
            stages, which correct for the perturbation, are kept. ``"keep"``: train on every stage.
    """

    cameras: tuple[str, ...] = ()
    image_size: int = 256
    fit: Literal["crop", "resize"] = "crop"
    augment: bool = False
    rescale: tuple[float, float] = (0.75, 1.25)
    instruction: Literal["random", "first"] = "random"
    tasks: tuple[str, ...] = ()
    episodes: tuple[str, ...] = ()
    bounds_margin: float = 0.04
    min_depth: float = 0.0
    max_depth: float = 10.0
    perturbed: Literal["skip", "keep"] = "skip"

    def __post_init__(self) -> None:
        if self.perturbed not in ("skip", "keep"):
            raise ValueError(f"perturbed: expected 'skip' or 'keep', got {self.perturbed!r}")
        if self.image_size not in (128, 256):
            raise ValueError(f"image_size: expected 128 or 256, got {self.image_size}")
        if self.fit not in ("crop", "resize"):
            raise ValueError(f"fit: expected 'crop' or 'resize', got {self.fit!r}")
        lo, hi = self.rescale
        if not (0 < lo <= hi) or not math.isfinite(hi):
            raise ValueError(f"rescale: expected 0 < lo <= hi, got {self.rescale}")
        if self.instruction not in ("random", "first"):
            raise ValueError(f"instruction: expected 'random' or 'first', got {self.instruction!r}")
        if not math.isfinite(self.bounds_margin) or self.bounds_margin < 0:
            raise ValueError(f"bounds_margin: expected >= 0, got {self.bounds_margin}")
        if not (0 <= self.min_depth < self.max_depth):
            raise ValueError(
                f"min_depth/max_depth: expected 0 <= min < max, got {self.min_depth}, {self.max_depth}"
            )

    @property
    def observation(self) -> ObservationConfig:
        """The preprocessing these settings give (the trainer saves it in the checkpoint)."""
        size = (self.image_size, self.image_size)
        return ObservationConfig(size, self.fit, self.min_depth, self.max_depth)


@dataclasses.dataclass(frozen=True)
class _EpisodeIndex:
    name: str
    task: str
    instructions: tuple[str, ...]
    poses: NDArray[np.float32]  # (K, 7) keyframe poses, unit quaternion with qw >= 0
    opens: NDArray[np.float32]  # (K,)
    labels: tuple[str, ...]  # (K - 1,)
    stages: tuple[int, ...]  # the stages n sampled (all but the skipped perturbed ones), increasing
    image_index: NDArray[np.int64]  # (K - 1,) index into the image arrays of each stage's start keyframe


def _canonical_pose(pose: NDArray[np.float64]) -> NDArray[np.float32]:
    out = np.array(pose, dtype=np.float64, copy=True)
    q = out[..., 3:]
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    flip = q[..., 3] < 0
    q[flip] *= -1.0
    return out.astype(np.float32)


def _perturbed_labels(metadata: Mapping[str, Any], store: object, name: str) -> frozenset[str]:
    """The ``perturbed_labels`` an episode's metadata names (none when absent)."""
    value = metadata.get("perturbed_labels", ())
    listed = isinstance(value, Sequence) and not isinstance(value, str)
    if not listed or not all(isinstance(v, str) for v in value):
        raise StoreError(
            f"{store}: episode {name!r}: field 'metadata.perturbed_labels': expected a list of labels, "
            f"got {value!r}"
        )
    return frozenset(value)


class KeyposeDataset(Dataset[dict[str, Any]]):
    """Samples ``(k^n, o^n, m^n, g, k^{n+1})`` from an :class:`EpisodeStore`.

    Episodes without stored labels get them from their task's schedule (``meta_labels.toml``); an episode that
    fits no schedule, lacks a camera or has no images at a stage's start keyframe is refused at construction
    with an error naming it.

    Args:
        store: the store (or its folder/URL).
        config: options (:class:`DatasetConfig`).
        bounds: workspace bounds to report; default computed from the keypose positions of these episodes
            plus ``config.bounds_margin`` (save them with the model: :meth:`WorkspaceBounds.save`).
        meta: label vocabulary and schedules (default: the package's file).

    Attributes:
        camera_names: camera order of every sample.
        bounds: :class:`WorkspaceBounds` of the data.
        episode_names: the episodes used, in order.
    """

    def __init__(
        self,
        store: EpisodeStore | str | os.PathLike[str],
        config: DatasetConfig | None = None,
        *,
        bounds: WorkspaceBounds | None = None,
        meta: MetaLabels | None = None,
    ) -> None:
        self.config = config or DatasetConfig()
        #: the preprocessing of every sample (frames → model inputs), saved in the checkpoint by the trainer
        self.observation: ObservationConfig = self.config.observation
        self._store = store if isinstance(store, EpisodeStore) else EpisodeStore(store)
        self._url = os.fspath(self._store.root) if self._store.root is not None else repr(store)
        meta = meta or load_meta_labels()
        names = list(self.config.episodes) or self._store.names()
        self._readers: dict[int, EpisodeReader] = {}
        self._pid = os.getpid()
        episodes: list[_EpisodeIndex] = []
        cameras: tuple[str, ...] = tuple(self.config.cameras)
        self._camera_sizes: dict[tuple[int, str], tuple[int, int]] = {}
        for name in names:
            reader = self._store.open(name)
            head = reader.header
            if self.config.tasks and head.task not in self.config.tasks:
                continue
            if head.num_keyframes < 2:
                logger.warning(
                    "%s: episode %r has %d keyframe(s), no stage; skipped",
                    self._store,
                    name,
                    head.num_keyframes,
                )
                continue
            if not cameras:
                cameras = reader.camera_names
            labels = head.labels
            if not labels:
                labels = meta.schedule(head.task).labels_for(head.num_keyframes - 1, episode=name)
            for i, label in enumerate(labels):
                if label not in meta.vocabulary:
                    raise LabelError(
                        f"{self._store}: episode {name!r}: field 'labels[{i}]': unknown label {label!r}; "
                        f"known labels: {list(meta.vocabulary)}"
                    )
            stages = tuple(range(len(labels)))
            if self.config.perturbed == "skip":
                perturbed = _perturbed_labels(head.metadata, self._store, name)
                stages = tuple(n for n in stages if labels[n] not in perturbed)
            e = len(episodes)
            for cam in cameras:
                if cam not in reader.camera_names:
                    raise StoreError(
                        f"{self._store}: episode {name!r}: field 'cameras': missing camera {cam!r} "
                        f"(has {list(reader.camera_names)})"
                    )
                h, w = reader.camera(cam).image_size
                size = self.config.image_size
                if self.config.fit == "crop" and (h < size or w < size):
                    raise StoreError(
                        f"{self._store}: episode {name!r}: camera {cam!r}: images are {h}x{w}, smaller than "
                        f"image_size {size} (use fit='resize')"
                    )
                self._camera_sizes[(e, cam)] = (h, w)
            image_index = []
            for n in range(head.num_keyframes - 1):
                frame = int(head.keyframes[n])
                try:
                    image_index.append(head.image_index(frame))
                except KeyError:
                    raise StoreError(
                        f"{self._store}: episode {name!r}: field 'image_frames': "
                        f"keyframe {n} (frame {frame}) has no camera images"
                    ) from None
            kf = head.keyframes
            episodes.append(
                _EpisodeIndex(
                    name=name,
                    task=head.task,
                    instructions=head.instructions or (meta.schedule(head.task).instruction,),
                    poses=_canonical_pose(head.ee_pose[kf]),
                    opens=head.gripper_open[kf].astype(np.float32),
                    labels=tuple(labels),
                    stages=stages,
                    image_index=np.asarray(image_index, np.int64),
                )
            )
            if not episodes[-1].instructions[0]:
                raise StoreError(
                    f"{self._store}: episode {name!r}: field 'instructions': none, and no default"
                )
            self._readers[e] = reader
        if not episodes:
            raise StoreError(f"{self._store}: no usable episodes (tasks filter {list(self.config.tasks)})")
        self._episodes = episodes
        self.camera_names: tuple[str, ...] = cameras
        self.episode_names: tuple[str, ...] = tuple(e.name for e in episodes)
        self._index: list[tuple[int, int]] = [(e, n) for e, ep in enumerate(episodes) for n in ep.stages]
        if not self._index:
            raise StoreError(f"{self._store}: no stage left to sample (every stage is a perturbed one)")
        self._starts = np.cumsum([0] + [len(ep.stages) for ep in episodes])
        skipped = sum(len(ep.labels) - len(ep.stages) for ep in episodes)
        if skipped:
            logger.info(
                "%s: %d perturbed stage(s) left out (DatasetConfig.perturbed = 'skip'), %d sampled",
                self._store,
                skipped,
                len(self._index),
            )
        self.bounds = bounds or compute_workspace_bounds(
            (ep.poses[:, :3] for ep in episodes), margin=self.config.bounds_margin
        )

    # ---- pickling for DataLoader workers (readers are reopened per process) ------------------------

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_readers"] = {}
        state["_pid"] = -1  # a new process: set up on first use
        return state

    def _reader(self, e: int) -> EpisodeReader:
        if os.getpid() != self._pid:
            # A DataLoader worker. Do not share the parent's open zarr groups, and give pointproc a fresh
            # 1-thread pool: a forked child has the parent's rayon pool without its threads (calls would
            # hang), and the workers are the parallelism.
            from metadp_deploy.pointcloud import set_num_threads

            set_num_threads(1)
            self._readers = {}
            self._pid = os.getpid()
        reader = self._readers.get(e)
        if reader is None:
            reader = self._store.open(self._episodes[e].name)
            self._readers[e] = reader
        return reader

    # ---- indexing -------------------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self._index)

    @property
    def num_episodes(self) -> int:
        """Number of episodes used."""
        return len(self._episodes)

    def episode_samples(self, e: int) -> range:
        """Sample indices of the stages of episode ``e`` (in order)."""
        return range(int(self._starts[e]), int(self._starts[e + 1]))

    def locate(self, i: int) -> tuple[str, int]:
        """``(episode name, stage n)`` of sample ``i``."""
        e, n = self._index[i]
        return self._episodes[e].name, n

    def __getitem__(self, i: int) -> dict[str, Any]:
        if not -len(self) <= i < len(self):
            raise IndexError(f"sample {i} out of range [0, {len(self)})")
        e, n = self._index[i]
        ep = self._episodes[e]
        rgb, pcd = self._observation(e, int(ep.image_index[n]))
        if self.config.augment:
            rgb, pcd = self._augment(rgb, pcd)
        if self.config.instruction == "random" and len(ep.instructions) > 1:
            instr = ep.instructions[int(torch.randint(len(ep.instructions), ()).item())]
        else:
            instr = ep.instructions[0]
        return {
            "rgb": rgb,
            "pcd": pcd,
            "ee_pose": torch.from_numpy(ep.poses[n].copy()),
            "ee_open": torch.tensor(float(ep.opens[n])),
            "meta_label": ep.labels[n],
            "instruction": instr,
            "target_pose": torch.from_numpy(ep.poses[n + 1].copy()),
            "target_open": torch.tensor(float(ep.opens[n + 1])),
            "task": ep.task,
            "camera_names": self.camera_names,
        }

    # ---- observation ----------------------------------------------------------------------------

    def _observation(self, e: int, j: int) -> tuple[torch.Tensor, torch.Tensor]:
        """``(ncam, 3, S, S)`` RGB in [0, 1] and world XYZ for image frame ``j`` of episode ``e``.

        Made by the one preprocessing function the policy is served with too
        (:func:`metadp_deploy.observation.observation_inputs`, all cameras in one native call).
        """
        reader = self._reader(e)
        images = []
        for cam in self.camera_names:
            info = reader.camera(cam)
            rgb, depth, points = reader.image(cam, j)
            images.append(CameraImages(rgb, info.K, info.pose_at(j), depth, info.depth_scale, points, cam))
        try:
            rgb_out, pcd_out = observation_inputs(images, self.observation)
        except ValueError as exc:
            raise StoreError(f"{self._store}: episode {self._episodes[e].name!r}: {exc}") from exc
        return torch.from_numpy(rgb_out), torch.from_numpy(pcd_out)

    def _augment(self, rgb: torch.Tensor, pcd: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Random nearest rescale + crop/pad of ``(ncam, 3, S, S)`` RGB and XYZ with shared offsets.

        The random numbers come from torch's generator (seeded per DataLoader worker).
        """
        lo, hi = self.config.rescale
        s = lo + (hi - lo) * float(torch.rand(()).item())
        size = rgb.shape[-1]
        new = max(1, round(size * s))
        if new == size:
            return rgb, pcd
        idx = nearest_index(size, new)  # source pixel of each of the `new` output pixels
        ncam = rgb.shape[0]
        rgb_f = rgb.numpy().reshape(ncam, 3, size * size)
        pcd_f = pcd.numpy().reshape(ncam, 3, size * size)
        if new > size:  # zoom in: crop a size x size window of the resized image (one gather)
            r0 = int(torch.randint(new - size + 1, ()).item())
            c0 = int(torch.randint(new - size + 1, ()).item())
            flat = (idx[r0 : r0 + size, None] * size + idx[None, c0 : c0 + size]).reshape(-1)
            rgb_o = np.take(rgb_f, flat, axis=2).reshape(rgb.shape)
            pcd_o = np.take(pcd_f, flat, axis=2).reshape(pcd.shape)
            return torch.from_numpy(rgb_o), torch.from_numpy(pcd_o)
        r0 = int(torch.randint(size - new + 1, ()).item())
        c0 = int(torch.randint(size - new + 1, ()).item())
        flat = (idx[:, None] * size + idx[None, :]).reshape(-1)
        rgb_o = np.zeros(rgb.shape, np.float32)
        pcd_o = np.full(pcd.shape, np.nan, np.float32)
        rgb_o[:, :, r0 : r0 + new, c0 : c0 + new] = np.take(rgb_f, flat, axis=2).reshape(ncam, 3, new, new)
        pcd_o[:, :, r0 : r0 + new, c0 : c0 + new] = np.take(pcd_f, flat, axis=2).reshape(ncam, 3, new, new)
        return torch.from_numpy(rgb_o), torch.from_numpy(pcd_o)


def collate(samples: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Stack samples into a batch: tensors gain a leading ``B``; strings become lists; ``camera_names`` stays
    one tuple (``ValueError`` if the samples disagree)."""
    if not samples:
        raise ValueError("collate: no samples")
    names = samples[0]["camera_names"]
    for s in samples[1:]:
        if s["camera_names"] != names:
            raise ValueError(f"collate: camera_names differ between samples: {names} vs {s['camera_names']}")
    out: dict[str, Any] = {"camera_names": tuple(names)}
    in_worker = torch.utils.data.get_worker_info() is not None
    for key in ("rgb", "pcd", "ee_pose", "ee_open", "target_pose", "target_open"):
        out[key] = _stack([s[key] for s in samples], shared=in_worker)
    for key in ("meta_label", "instruction", "task"):
        out[key] = [s[key] for s in samples]
    return out


def _stack(tensors: list[torch.Tensor], *, shared: bool) -> torch.Tensor:
    """``torch.stack``; in a DataLoader worker straight into shared memory (saves the copy the worker would
    otherwise make to send the batch to the main process, as torch's default collate does)."""
    if not shared:
        return torch.stack(tensors)
    first = tensors[0]
    storage = first.untyped_storage()._new_shared(len(tensors) * first.numel() * first.element_size())  # type: ignore[no-untyped-call]
    buf = first.new(storage).resize_(len(tensors), *first.shape)
    return torch.stack(tensors, out=buf)


class EpisodeChunkSampler(Sampler[list[int]]):
    """Batch sampler: each batch holds, for ``episodes_per_batch`` episodes, a chunk of up to ``chunk_size``
    consecutive stages (3D Diffuser Actor's ``max_episode_length`` = 5), so a batch has at most
    ``episodes_per_batch * chunk_size`` samples.

    Use as ``DataLoader(dataset, batch_sampler=EpisodeChunkSampler(dataset, 8), collate_fn=collate)``; call
    :meth:`set_epoch` each epoch for a new order.

    Args:
        dataset: the dataset.
        episodes_per_batch: episodes per batch.
        chunk_size: consecutive stages per episode.
        shuffle: random episode order and chunk start (else all episodes in order, chunks from stage 0).
        seed: base seed (combined with the epoch).
        drop_last: drop a last batch with fewer episodes.
    """

    def __init__(
        self,
        dataset: KeyposeDataset,
        episodes_per_batch: int,
        chunk_size: int = 5,
        *,
        shuffle: bool = True,
        seed: int = 0,
        drop_last: bool = False,
    ) -> None:
        if episodes_per_batch < 1 or chunk_size < 1:
            raise ValueError(
                f"episodes_per_batch/chunk_size: expected >= 1, got {episodes_per_batch}, {chunk_size}"
            )
        self.dataset = dataset
        self.episodes_per_batch = episodes_per_batch
        self.chunk_size = chunk_size
        self.shuffle = shuffle
        self.seed = seed
        self.drop_last = drop_last
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Use a different random order for ``epoch``."""
        self.epoch = epoch

    def __len__(self) -> int:
        n = self.dataset.num_episodes
        return n // self.episodes_per_batch if self.drop_last else math.ceil(n / self.episodes_per_batch)

    def __iter__(self) -> Iterator[list[int]]:
        rng = np.random.default_rng((self.seed, self.epoch))
        order = (
            rng.permutation(self.dataset.num_episodes)
            if self.shuffle
            else np.arange(self.dataset.num_episodes)
        )
        batch: list[int] = []
        count = 0
        for e in order:
            samples = self.dataset.episode_samples(int(e))
            span = len(samples)
            take = min(self.chunk_size, span)
            start = int(rng.integers(0, span - take + 1)) if self.shuffle else 0
            batch.extend(samples[start : start + take])
            count += 1
            if count == self.episodes_per_batch:
                yield batch
                batch, count = [], 0
        if batch and not self.drop_last:
            yield batch
