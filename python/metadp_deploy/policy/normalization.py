"""Workspace normalisation: xyz in metres ↔ the cube [-1, 1]³ (3D Diffuser Actor's ``normalize_pos``).

The same bounds map the point maps, the current end-effector position and the target keypose; they are
stored in every checkpoint's :class:`~metadp_deploy.policy.config.ModelConfig`.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
import torch
from numpy.typing import NDArray

__all__ = ["Workspace", "bounds_from_positions"]


class Workspace:
    """Axis-aligned bounds ``lo < hi`` (metres, world frame)."""

    def __init__(self, lo: Iterable[float], hi: Iterable[float]) -> None:
        self.lo = torch.tensor(list(lo), dtype=torch.float32)
        self.hi = torch.tensor(list(hi), dtype=torch.float32)
        if self.lo.shape != (3,) or self.hi.shape != (3,) or not bool((self.lo < self.hi).all()):
            raise ValueError(
                f"workspace: expected 3-vectors lo < hi, got {self.lo.tolist()}, {self.hi.tolist()}"
            )

    def normalize(self, xyz: torch.Tensor, dim: int = -1) -> torch.Tensor:
        """Metres → [-1, 1] along axis ``dim`` (size 3) of ``xyz``; NaN stays NaN."""
        shape = [1] * xyz.ndim
        shape[dim] = 3
        lo = self.lo.to(xyz).view(shape)
        hi = self.hi.to(xyz).view(shape)
        return (xyz - lo) / (hi - lo) * 2.0 - 1.0

    def denormalize(self, xyz: torch.Tensor, dim: int = -1) -> torch.Tensor:
        """[-1, 1] → metres (inverse of :meth:`normalize`)."""
        shape = [1] * xyz.ndim
        shape[dim] = 3
        lo = self.lo.to(xyz).view(shape)
        hi = self.hi.to(xyz).view(shape)
        return (xyz + 1.0) / 2.0 * (hi - lo) + lo


def bounds_from_positions(
    positions: NDArray[np.floating], buffer: float = 0.04
) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """Bounds of ``(N, 3)`` end-effector positions ± ``buffer`` metres (as 3D Diffuser Actor's bounds)."""
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] == 0:
        raise ValueError(f"positions: expected a non-empty (N, 3) array, got shape {p.shape}")
    if not np.isfinite(p).all():
        raise ValueError("positions: NaN or inf in the end-effector positions")
    lo = p.min(axis=0) - buffer
    hi = p.max(axis=0) + buffer
    return (float(lo[0]), float(lo[1]), float(lo[2])), (float(hi[0]), float(hi[1]), float(hi[2]))
