"""Farthest point sampling over token vectors (3D Diffuser Actor samples in feature space), in torch.

Invalid tokens are never picked while a valid one is left; picks past the number of valid tokens repeat a
valid token and are flagged invalid in the returned mask, so attention can ignore them.
"""

from __future__ import annotations

import torch

__all__ = ["farthest_point_sample"]


def farthest_point_sample(
    points: torch.Tensor, k: int, valid: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Textbook FPS from the first valid token, per batch item.

    Args:
        points: ``(B, N, D)`` vectors (features or xyz); distances are squared Euclidean in float32.
        k: samples per item, ``1 <= k <= N``.
        valid: ``(B, N)`` bool, or None when every token is valid.

    Returns:
        ``(B, k)`` int64 indices and ``(B, k)`` bool mask of the real (distinct, valid) picks.
    """
    b, n, _ = points.shape
    if not 1 <= k <= n:
        raise ValueError(f"k: expected 1..{n}, got {k}")
    pts = points.detach().float()
    if valid is None:
        valid = torch.ones(b, n, dtype=torch.bool, device=pts.device)
    n_valid = valid.sum(dim=1)
    if bool((n_valid == 0).any()):
        raise ValueError("farthest_point_sample: a batch item has no valid token")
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
