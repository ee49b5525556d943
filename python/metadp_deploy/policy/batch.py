"""Validation and conversion of training batches (the data → policy contract of ``docs/architecture.md``).

:func:`prepare_batch` checks a collated batch (shapes, dtypes, camera names, finite poses, known meta
labels, point maps that may hold NaN holes but must have valid points) and turns it into model tensors:
normalised point maps and positions, language tokens, label indices and the 9-D keypose target.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from metadp_deploy.policy.config import ModelConfig
from metadp_deploy.policy.language import InstructionBank
from metadp_deploy.policy.normalization import Workspace
from metadp_deploy.policy.rotation import matrix_to_6d, quaternion_xyzw_to_matrix

__all__ = ["BatchError", "PreparedBatch", "check_images", "check_poses", "label_indices", "prepare_batch"]

REQUIRED_KEYS = (
    "rgb",
    "pcd",
    "ee_pose",
    "meta_label",
    "instruction",
    "target_pose",
    "target_open",
    "camera_names",
)


class BatchError(ValueError):
    """A batch or observation does not follow the contract; the message names the field."""


def _tensor(name: str, value: Any) -> torch.Tensor:
    if isinstance(value, np.ndarray):
        value = torch.from_numpy(np.ascontiguousarray(value))
    if not isinstance(value, torch.Tensor):
        raise BatchError(f"{name}: expected a tensor or numpy array, got {type(value).__name__}")
    if not value.is_floating_point():
        raise BatchError(f"{name}: expected a floating-point dtype, got {value.dtype}")
    return value.float()


def check_images(rgb: Any, pcd: Any, cfg: ModelConfig, *, batched: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """Validate ``rgb``/``pcd`` ``([B,] ncam, 3, H, W)`` against ``cfg``; returns float32 tensors."""
    rgb_t, pcd_t = _tensor("rgb", rgb), _tensor("pcd", pcd)
    ncam = len(cfg.camera_names)
    want = (ncam, 3, *cfg.image_size)
    lead = "(B, " if batched else "("
    for name, t in (("rgb", rgb_t), ("pcd", pcd_t)):
        shape = tuple(t.shape[1:]) if batched else tuple(t.shape)
        if t.ndim != len(want) + int(batched) or shape != want:
            raise BatchError(
                f"{name}: expected shape {lead}{', '.join(map(str, want))}) = (cameras "
                f"{list(cfg.camera_names)}, 3, H, W), got {tuple(t.shape)}"
            )
    if rgb_t.shape[:-4] != pcd_t.shape[:-4]:
        raise BatchError(f"rgb/pcd: batch sizes differ ({tuple(rgb_t.shape)} vs {tuple(pcd_t.shape)})")
    if not bool(torch.isfinite(rgb_t).all()):
        raise BatchError("rgb: contains NaN or inf")
    if float(rgb_t.min()) < -1e-3 or float(rgb_t.max()) > 1.0 + 1e-3:
        raise BatchError(
            f"rgb: expected values in [0, 1], got [{float(rgb_t.min()):.3g}, {float(rgb_t.max()):.3g}]"
        )
    if bool(torch.isinf(pcd_t).any()):
        raise BatchError("pcd: contains inf (invalid pixels must be NaN)")
    flat = (
        pcd_t.reshape(-1, ncam * 3 * cfg.image_size[0] * cfg.image_size[1])
        if batched
        else pcd_t.reshape(1, -1)
    )
    empty = (~torch.isfinite(flat)).all(dim=1)
    if bool(empty.any()):
        raise BatchError(
            f"pcd: item(s) {torch.nonzero(empty).flatten().tolist()} have no valid point (all NaN)"
        )
    return rgb_t, pcd_t


def check_poses(name: str, pose: Any, *, batched: bool) -> torch.Tensor:
    """Validate ``([B,] 7)`` poses ``[x, y, z, qx, qy, qz, qw]``: finite, unit quaternion (±1e-3)."""
    t = _tensor(name, pose)
    if t.ndim != 1 + int(batched) or t.shape[-1] != 7:
        raise BatchError(
            f"{name}: expected shape {'(B, 7)' if batched else '(7,)'} [x y z qx qy qz qw], "
            f"got {tuple(t.shape)}"
        )
    if not bool(torch.isfinite(t).all()):
        raise BatchError(f"{name}: contains NaN or inf")
    norm = t[..., 3:].norm(dim=-1)
    if bool(((norm - 1).abs() > 1e-3).any()):
        raise BatchError(
            f"{name}: quaternion (xyzw) must have unit norm, got norms {norm.flatten()[:4].tolist()}"
        )
    return t


def label_indices(labels: Sequence[str], cfg: ModelConfig) -> torch.Tensor:
    """Meta label strings → ``(B,)`` int64 indices into ``cfg.meta_labels``; unknown names are an error."""
    vocab = {name: i for i, name in enumerate(cfg.meta_labels)}
    out = []
    for i, lab in enumerate(labels):
        if not isinstance(lab, str):
            raise BatchError(f"meta_label[{i}]: expected str, got {type(lab).__name__}")
        if lab not in vocab:
            raise BatchError(
                f"meta_label[{i}]: unknown label {lab!r}; the model knows {list(cfg.meta_labels)}"
            )
        out.append(vocab[lab])
    return torch.tensor(out, dtype=torch.long)


def _strings(name: str, value: Any, b: int) -> list[str]:
    if isinstance(value, str) or not isinstance(value, Sequence) or len(value) != b:
        raise BatchError(f"{name}: expected a list of {b} strings, got {type(value).__name__}")
    return list(value)


@dataclasses.dataclass
class PreparedBatch:
    """Model-ready tensors (on one device).

    Attributes:
        rgb: ``(B, ncam, 3, H, W)``; pcd: same, workspace-normalised (NaN holes kept).
        lang / lang_mask: ``(B, L, D)`` and ``(B, L)``.
        ee_pos: ``(B, 3)`` normalised; meta: ``(B,)`` int64.
        x0: ``(B, 9)`` target ``[pos (normalised), rot 6D]``; target_open: ``(B,)``.
        target_pose: ``(B, 7)`` metres/xyzw (for validation metrics); tasks: task names.
    """

    rgb: torch.Tensor
    pcd: torch.Tensor
    lang: torch.Tensor
    lang_mask: torch.Tensor
    ee_pos: torch.Tensor
    meta: torch.Tensor
    x0: torch.Tensor
    target_open: torch.Tensor
    target_pose: torch.Tensor
    tasks: list[str]

    def encode_args(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        return self.rgb, self.pcd, self.lang, self.lang_mask, self.ee_pos


def prepare_batch(
    batch: Mapping[str, Any], cfg: ModelConfig, bank: InstructionBank, device: torch.device | str = "cpu"
) -> PreparedBatch:
    """Validate a collated batch and convert it (see the module docstring)."""
    if not isinstance(batch, Mapping):
        raise BatchError(f"batch: expected a dict, got {type(batch).__name__}")
    missing = [k for k in REQUIRED_KEYS if k not in batch]
    if missing:
        raise BatchError(f"batch: missing key(s) {missing}")
    cams = tuple(batch["camera_names"])
    if cams != tuple(cfg.camera_names):
        raise BatchError(
            f"camera_names: the model takes cameras {list(cfg.camera_names)} in this order, got {list(cams)}"
        )
    rgb, pcd = check_images(batch["rgb"], batch["pcd"], cfg, batched=True)
    b = rgb.shape[0]
    ee = check_poses("ee_pose", batch["ee_pose"], batched=True)
    target = check_poses("target_pose", batch["target_pose"], batched=True)
    t_open = _tensor("target_open", batch["target_open"]).reshape(-1)
    for name, t in (("ee_pose", ee), ("target_pose", target), ("target_open", t_open)):
        if t.shape[0] != b:
            raise BatchError(f"{name}: batch size {t.shape[0]} differs from rgb's {b}")
    if not bool(((t_open == 0) | (t_open == 1)).all()):
        raise BatchError(f"target_open: expected 0/1 values, got {t_open.tolist()[:8]}")
    meta = label_indices(_strings("meta_label", batch["meta_label"], b), cfg)
    instr = _strings("instruction", batch["instruction"], b)
    tasks = _strings("task", batch["task"], b) if "task" in batch else [""] * b
    ws = Workspace(cfg.workspace_min, cfg.workspace_max)
    lang, lang_mask = bank.batch(instr)
    rot6d = matrix_to_6d(quaternion_xyzw_to_matrix(target[:, 3:]))
    x0 = torch.cat([ws.normalize(target[:, :3]), rot6d], dim=1)
    dev = torch.device(device)
    return PreparedBatch(
        rgb=rgb.to(dev),
        pcd=ws.normalize(pcd, dim=-3).to(dev),
        lang=lang.to(dev),
        lang_mask=lang_mask.to(dev),
        ee_pos=ws.normalize(ee[:, :3]).to(dev),
        meta=meta.to(dev),
        x0=x0.to(dev),
        target_open=t_open.to(dev),
        target_pose=target.to(dev),
        tasks=tasks,
    )
