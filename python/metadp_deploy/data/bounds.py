"""Workspace bounds for position normalisation, computed from the data and saved with the model.

3D Diffuser Actor normalises every position (point cloud, current pose, target) to [-1, 1] with the min/max
of the end-effector positions over the training keyposes, plus a buffer (0.04 m).
:func:`compute_workspace_bounds` does the same; the result is saved (JSON) so that training and inference
use the same bounds.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from metadp_deploy.fileio import atomic_write_text

__all__ = ["WorkspaceBounds", "compute_workspace_bounds"]


@dataclasses.dataclass(frozen=True)
class WorkspaceBounds:
    """An axis-aligned box in the robot base frame, metres.

    Attributes:
        lo: ``(3,)`` lower corner (margin included).
        hi: ``(3,)`` upper corner (margin included), ``hi > lo`` on every axis.
        margin: the margin that was added to the data's min/max, metres.
    """

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    margin: float = 0.04

    def __post_init__(self) -> None:
        lo = tuple(float(x) for x in self.lo)
        hi = tuple(float(x) for x in self.hi)
        if len(lo) != 3 or len(hi) != 3:
            raise ValueError(f"WorkspaceBounds: lo/hi: expected 3 values each, got {lo}, {hi}")
        if not all(np.isfinite(lo + hi)) or not all(h > lo_ for lo_, h in zip(lo, hi, strict=True)):
            raise ValueError(f"WorkspaceBounds: expected finite lo < hi on every axis, got lo={lo}, hi={hi}")
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)

    @property
    def size(self) -> NDArray[np.float64]:
        """``(3,)`` edge lengths."""
        out: NDArray[np.float64] = np.asarray(self.hi) - np.asarray(self.lo)
        return out

    def normalize(self, xyz: ArrayLike) -> NDArray[np.float64]:
        """Map ``(..., 3)`` metres to [-1, 1] over the box (NaN stays NaN)."""
        p = np.asarray(xyz, dtype=np.float64)
        lo, hi = np.asarray(self.lo), np.asarray(self.hi)
        out: NDArray[np.float64] = (p - lo) / (hi - lo) * 2.0 - 1.0
        return out

    def denormalize(self, xyz: ArrayLike) -> NDArray[np.float64]:
        """Inverse of :meth:`normalize`."""
        p = np.asarray(xyz, dtype=np.float64)
        lo, hi = np.asarray(self.lo), np.asarray(self.hi)
        out: NDArray[np.float64] = (p + 1.0) / 2.0 * (hi - lo) + lo
        return out

    def to_dict(self) -> dict[str, Any]:
        """Plain data (JSON/TOML/checkpoint config)."""
        return {"lo": list(self.lo), "hi": list(self.hi), "margin": self.margin}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> WorkspaceBounds:
        """Inverse of :meth:`to_dict` (``ValueError`` naming the missing key)."""
        for key in ("lo", "hi"):
            if key not in data:
                raise ValueError(f"WorkspaceBounds: missing key {key!r}")
        return cls(tuple(data["lo"]), tuple(data["hi"]), float(data.get("margin", 0.0)))

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write JSON atomically."""
        atomic_write_text(path, json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> WorkspaceBounds:
        """Read a file written by :meth:`save`."""
        p = Path(path)
        try:
            return cls.from_dict(json.loads(p.read_text(encoding="utf-8")))
        except (json.JSONDecodeError, ValueError, TypeError) as exc:
            raise ValueError(f"{p}: not a workspace-bounds file: {exc}") from exc

    @classmethod
    def from_points(cls, xyz: ArrayLike, margin: float = 0.04) -> WorkspaceBounds:
        """Min/max of ``(N, 3)`` positions, grown by ``margin`` metres on each side."""
        p = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
        p = p[np.all(np.isfinite(p), axis=1)]
        if p.shape[0] == 0:
            raise ValueError("WorkspaceBounds.from_points: no finite positions")
        if not np.isfinite(margin) or margin < 0:
            raise ValueError(f"margin: expected a finite number >= 0, got {margin}")
        lo = p.min(axis=0) - margin
        hi = p.max(axis=0) + margin
        hi = np.maximum(hi, lo + 1e-6)
        return cls(tuple(lo.tolist()), tuple(hi.tolist()), float(margin))


def compute_workspace_bounds(positions: Iterable[ArrayLike], margin: float = 0.04) -> WorkspaceBounds:
    """Bounds of the keypose positions of several episodes.

    Args:
        positions: per episode, ``(K, 3)`` end-effector positions at its keyframes (metres).
        margin: metres added on each side (3D Diffuser Actor: 0.04).
    """
    chunks = [np.asarray(p, dtype=np.float64).reshape(-1, 3) for p in positions]
    if not chunks:
        raise ValueError("compute_workspace_bounds: no episodes")
    return WorkspaceBounds.from_points(np.concatenate(chunks), margin)
