"""A small synthetic keypose dataset with exactly the sample/batch layout of ``docs/architecture.md``.

For smoke tests of the trainer and for ``metadp-deploy train --data synthetic:N`` (N episodes). Each
episode puts one coloured block on a table at a random position and yaw; its keyposes (top-down grasp) are

====  =================================  ========  =============
k     pose                               open      meta label of the step k → k+1
====  =================================  ========  =============
0     home (0, 0, 0.40)                  1         ``pre-grasp``
1     above the block (z 0.15), yaw θ    1         ``grasp``
2     at the block (z 0.03), yaw θ       0         ``raise``
3     lifted (z 0.30), yaw θ             0         (``pick_block`` only) ``release``
4     over the goal (0.2, -0.2, 0.10)    1
====  =================================  ========  =============

Task ``pick_block`` (red block, all four steps) and ``lift_block`` (green block, the first three). Every
camera sees the table from above through its own affine pixel → xy map; the organized point map has a few
NaN holes, like a real depth camera. Everything is a deterministic function of ``(seed, index)``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

__all__ = ["SYNTHETIC_TASKS", "SyntheticKeyposeDataset", "collate"]

SYNTHETIC_TASKS: dict[str, dict[str, Any]] = {
    "pick_block": {
        "instruction": "pick up the red block and put it on the goal",
        "color": (0.85, 0.15, 0.1),
        "labels": ("pre-grasp", "grasp", "raise", "release"),
    },
    "lift_block": {
        "instruction": "lift the green block",
        "color": (0.1, 0.75, 0.2),
        "labels": ("pre-grasp", "grasp", "raise"),
    },
}

BLOCK = 0.06  # block edge, metres
HEIGHT = 0.05


def _quat_topdown(yaw: float) -> np.ndarray:
    """xyzw of ``Rz(yaw) · Rx(π)`` (gripper pointing down), with ``qw >= 0``."""
    # Rz(yaw) = (0, 0, sin(yaw/2), cos(yaw/2)) and Rx(π) = (1, 0, 0, 0) in xyzw; their product is
    # (cos(yaw/2), sin(yaw/2), 0, 0): qw = 0, which satisfies the qw >= 0 convention.
    return np.array([math.cos(yaw / 2), math.sin(yaw / 2), 0.0, 0.0])


class SyntheticKeyposeDataset(torch.utils.data.Dataset[dict[str, Any]]):
    """``num_episodes`` synthetic episodes; one item per keypose step (see the module docstring).

    Args:
        num_episodes: episodes (the item count is the sum of their steps).
        image_size: ``(H, W)``.
        camera_names: cameras (each with its own view of the table).
        tasks: which of :data:`SYNTHETIC_TASKS` to cycle through (episode ``e`` gets task ``e % len(tasks)``).
        seed: base seed of the scene layouts.
        hole_fraction: share of point-map pixels set to NaN.
    """

    def __init__(
        self,
        num_episodes: int,
        *,
        image_size: tuple[int, int] = (32, 32),
        camera_names: Sequence[str] = ("front", "wrist"),
        tasks: Sequence[str] = ("pick_block",),
        seed: int = 0,
        hole_fraction: float = 0.02,
    ) -> None:
        if num_episodes < 1:
            raise ValueError(f"num_episodes: expected >= 1, got {num_episodes}")
        unknown = [t for t in tasks if t not in SYNTHETIC_TASKS]
        if unknown or not tasks:
            raise ValueError(f"tasks: expected names from {sorted(SYNTHETIC_TASKS)}, got {list(tasks)}")
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.camera_names = tuple(camera_names)
        self.seed, self.hole_fraction = seed, hole_fraction
        self.tasks = tuple(tasks)
        self.items: list[tuple[int, int]] = []
        for e in range(num_episodes):
            steps = len(SYNTHETIC_TASKS[self.tasks[e % len(self.tasks)]]["labels"])
            self.items += [(e, s) for s in range(steps)]

    def __len__(self) -> int:
        return len(self.items)

    def task_of(self, index: int) -> str:
        """Task name of item ``index`` (cheap: no rendering)."""
        return self.tasks[self.items[index][0] % len(self.tasks)]

    def episode_of(self, index: int) -> int:
        """Episode number of item ``index``."""
        return self.items[index][0]

    def _layout(self, episode: int) -> tuple[float, float, float]:
        rng = np.random.default_rng([self.seed, episode])
        bx, by = rng.uniform(-0.25, 0.25, size=2)
        yaw = rng.uniform(-math.pi / 4, math.pi / 4)
        return float(bx), float(by), float(yaw)

    def keyposes(self, episode: int) -> list[tuple[np.ndarray, float]]:
        """The episode's keyposes ``[(pose (7,) float32, open)]``."""
        bx, by, yaw = self._layout(episode)
        home = np.array([0.0, 0.0, 0.40, *_quat_topdown(0.0)])
        q = _quat_topdown(yaw)
        poses = [
            (home, 1.0),
            (np.array([bx, by, 0.15, *q]), 1.0),
            (np.array([bx, by, 0.03, *q]), 0.0),
            (np.array([bx, by, 0.30, *q]), 0.0),
            (np.array([0.2, -0.2, 0.10, *_quat_topdown(0.0)]), 1.0),
        ]
        return [(p.astype(np.float32), o) for p, o in poses]

    def _render(self, episode: int, task: str, index: int) -> tuple[np.ndarray, np.ndarray]:
        h, w = self.image_size
        bx, by, yaw = self._layout(episode)
        color = np.array(SYNTHETIC_TASKS[task]["color"], dtype=np.float32)
        rgb = np.empty((len(self.camera_names), 3, h, w), np.float32)
        pcd = np.empty((len(self.camera_names), 3, h, w), np.float32)
        rng = np.random.default_rng([self.seed, episode, index, 7])
        vv, uu = np.meshgrid(np.arange(h, dtype=np.float32), np.arange(w, dtype=np.float32), indexing="ij")
        for c in range(len(self.camera_names)):
            span = 0.8 if c == 0 else 0.6  # metres across the image
            ang = 0.3 * c
            u = (uu / (w - 1) - 0.5) * span
            v = (vv / (h - 1) - 0.5) * span
            x = math.cos(ang) * u - math.sin(ang) * v
            y = math.sin(ang) * u + math.cos(ang) * v
            dx, dy = x - bx, y - by
            lx = math.cos(-yaw) * dx - math.sin(-yaw) * dy
            ly = math.sin(-yaw) * dx + math.cos(-yaw) * dy
            on_block = (np.abs(lx) <= BLOCK / 2) & (np.abs(ly) <= BLOCK / 2)
            z = np.where(on_block, HEIGHT, 0.0).astype(np.float32)
            checker = (((x * 10).astype(np.int64) + (y * 10).astype(np.int64)) % 2).astype(np.float32)
            table = 0.45 + 0.1 * checker
            for ch in range(3):
                rgb[c, ch] = np.where(on_block, color[ch], table)
            pcd[c, 0], pcd[c, 1], pcd[c, 2] = x, y, z
            holes = rng.random((h, w)) < self.hole_fraction
            pcd[c][:, holes] = np.nan
        return rgb, pcd

    def __getitem__(self, index: int) -> dict[str, Any]:
        if not 0 <= index < len(self.items):
            raise IndexError(f"index {index} out of range for {len(self.items)} items")
        episode, step = self.items[index]
        task = self.task_of(index)
        spec = SYNTHETIC_TASKS[task]
        poses = self.keyposes(episode)
        rgb, pcd = self._render(episode, task, index)
        cur, cur_open = poses[step]
        nxt, nxt_open = poses[step + 1]
        return {
            "rgb": torch.from_numpy(rgb),
            "pcd": torch.from_numpy(pcd),
            "ee_pose": torch.from_numpy(cur),
            "ee_open": torch.tensor(cur_open, dtype=torch.float32),
            "meta_label": spec["labels"][step],
            "instruction": spec["instruction"],
            "target_pose": torch.from_numpy(nxt),
            "target_open": torch.tensor(nxt_open, dtype=torch.float32),
            "task": task,
            "camera_names": self.camera_names,
        }


def collate(samples: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Stack samples into the batch layout (tensors stacked, strings listed, one ``camera_names``)."""
    if not samples:
        raise ValueError("collate: expected at least one sample")
    cams = samples[0]["camera_names"]
    if any(tuple(s["camera_names"]) != tuple(cams) for s in samples):
        raise ValueError("camera_names: samples of one batch must share the camera order")
    out: dict[str, Any] = {"camera_names": tuple(cams)}
    for key in ("rgb", "pcd", "ee_pose", "ee_open", "target_pose", "target_open"):
        out[key] = torch.stack([torch.as_tensor(s[key]) for s in samples])
    for key in ("meta_label", "instruction", "task"):
        out[key] = [s[key] for s in samples]
    return out
