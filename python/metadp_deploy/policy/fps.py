"""Farthest point sampling over token vectors (3D Diffuser Actor samples in feature space).

CPU tensors go through pointproc's native kernel (:func:`metadp_deploy.pointcloud.
farthest_point_sampling_features`: GIL released, its own thread pool); other devices run the torch loop
:func:`farthest_point_sample_torch`. Both give the same indices: the native distances follow torch's CPU
summation order bit for bit (see that function for the tolerance on other vector widths).

Invalid tokens are never picked while a valid one is left; picks past the number of valid tokens repeat a
valid token and are flagged invalid in the returned mask, so attention can ignore them. Indices carry no
gradient.
"""

from __future__ import annotations

import functools
import logging
from typing import Literal

import torch

from metadp_deploy import pointcloud

__all__ = ["farthest_point_sample", "farthest_point_sample_torch"]

logger = logging.getLogger(__name__)


def farthest_point_sample(
    points: torch.Tensor, k: int, valid: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Textbook FPS from the first valid token, per batch item.

    Args:
        points: ``(B, N, D)`` vectors (features or xyz); distances are squared Euclidean in float32.
        k: samples per item, ``1 <= k <= N``.
        valid: ``(B, N)`` bool, or None when every token is valid.

    Returns:
        ``(B, k)`` int64 indices and ``(B, k)`` bool mask of the real (distinct, valid) picks, on the
        device of ``points``.
    """
    _check(points, k, valid)
    if points.device.type != "cpu":
        return farthest_point_sample_torch(points, k, valid)
    feats = points.detach().float().contiguous().numpy()
    mask = None if valid is None else valid.detach().contiguous().numpy()
    idx, real = pointcloud.farthest_point_sampling_features(feats, k, mask, lanes=_torch_sum_lanes())
    return torch.from_numpy(idx), torch.from_numpy(real)


def farthest_point_sample_torch(
    points: torch.Tensor, k: int, valid: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """The torch loop (any device; the reference of the native path): arguments and result as
    :func:`farthest_point_sample`."""
    _check(points, k, valid)
    b, n, _ = points.shape
    pts = points.detach().float()
    _check_finite(pts, valid)
    if valid is None:
        valid = torch.ones(b, n, dtype=torch.bool, device=pts.device)
    n_valid = valid.sum(dim=1)
    dist = torch.full((b, n), float("inf"), device=pts.device)
    dist = torch.where(valid, dist, torch.full_like(dist, -1.0))
    idx = torch.empty(b, k, dtype=torch.long, device=pts.device)
    far = valid.to(torch.uint8).argmax(dim=1)
    rows = torch.arange(b, device=pts.device)
    for i in range(k):
        idx[:, i] = far
        centre = pts[rows, far][:, None]  # (B, 1, D)
        d = (pts - centre).pow(2).sum(-1)
        dist = torch.where(valid, torch.minimum(dist, d), dist)
        far = dist.argmax(dim=1)
    mask = torch.arange(k, device=pts.device)[None] < n_valid[:, None]
    return idx, mask


def _check(points: torch.Tensor, k: int, valid: torch.Tensor | None) -> None:
    """The same errors on every device: shapes, ``k``, an item without a valid token (the native kernel
    checks finiteness itself; the torch loop calls :func:`_check_finite`)."""
    if points.ndim != 3:
        raise ValueError(f"points: expected shape (B, N, D), got {tuple(points.shape)}")
    b, n, _ = points.shape
    if not 1 <= k <= n:
        raise ValueError(f"k: expected 1..{n}, got {k}")
    if valid is not None:
        if valid.dtype != torch.bool or tuple(valid.shape) != (b, n):
            raise ValueError(
                f"valid: expected a ({b}, {n}) bool tensor, got {valid.dtype} {tuple(valid.shape)}"
            )
        if bool((valid.sum(dim=1) == 0).any()):
            raise ValueError("farthest_point_sample: a batch item has no valid token")


def _check_finite(points: torch.Tensor, valid: torch.Tensor | None) -> None:
    finite = torch.isfinite(points).all(dim=-1)
    bad = ~finite if valid is None else ~finite & valid
    if bool(bad.any()):
        item, token = (int(v) for v in torch.nonzero(bad)[0])
        raise ValueError(f"points: batch item {item}: valid token {token} is not finite")


@functools.cache
def _torch_sum_lanes() -> Literal[8, 16]:
    """The float32 vector width of torch's CPU sum kernel, whose summation order the native distances copy.

    Measured, not read off the CPU: torch builds register most kernels, the sum among them, only up to AVX2
    (8 floats) even where ``torch.backends.cpu.get_cpu_capability()`` says AVX512. The probe sums rows of 24
    floats, where the two widths add in different orders (8 lanes: three vectors lane by lane, then the
    lanes; 16 lanes: one vector, the 8 leftover scalars, then the lanes), and keeps the width whose order
    torch reproduces bit for bit (8 when neither does, with a warning: near-ties may then break otherwise).
    """
    rows = torch.rand(256, 24, generator=torch.Generator().manual_seed(0), dtype=torch.float32) * 3
    got = rows.sum(-1)
    eight = (rows[:, 0:8] + rows[:, 8:16]) + rows[:, 16:24]
    sixteen = rows[:, 0:16]
    by_lanes: dict[int, torch.Tensor] = {}
    for lanes, vec, tail in ((8, eight, rows[:, :0]), (16, sixteen, rows[:, 16:24])):
        acc = torch.zeros(rows.shape[0], dtype=torch.float32)
        for j in range(tail.shape[1]):
            acc = acc + tail[:, j]
        for j in range(vec.shape[1]):
            acc = acc + vec[:, j]
        by_lanes[lanes] = acc
    if torch.equal(got, by_lanes[16]) and not torch.equal(got, by_lanes[8]):
        return 16
    if not torch.equal(got, by_lanes[8]):
        logger.warning(
            "torch's CPU sum follows neither the 8- nor the 16-lane order; native FPS near-ties may differ"
        )
    return 8
