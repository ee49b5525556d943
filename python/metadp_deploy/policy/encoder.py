"""Scene encoder: backbone → feature pyramid → one feature level lifted to 3D by the camera's point map.

Given RGB ``(B, ncam, 3, H, W)`` in [0, 1] and the organized world XYZ map ``(B, ncam, 3, H, W)`` already
normalised to the workspace cube (NaN where depth is invalid), it returns scene tokens ``(B, N, F)`` with
positions ``(B, N, 3)`` and a validity mask ``(B, N)``, ``N = ncam · h · w`` for the ``h × w`` feature map
of the token level (32×32 per camera at 256² / stride 8 or 128² / stride 4).

Lifting: 3D Diffuser Actor resizes the XYZ map bilinearly to the feature size. Here invalid pixels are
left out of that average: ``pos = interp(valid · xyz) / interp(valid)``; a token is valid where any of its
interpolation taps is. With no invalid pixels this equals plain bilinear resizing.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from metadp_deploy.policy.backbones import LEVELS, Backbone

__all__ = ["FeaturePyramid", "SceneEncoder", "lift_points"]


class FeaturePyramid(nn.Module):
    """Top-down feature pyramid (as torchvision's ``FeaturePyramidNetwork``, without extra blocks), kept to
    the levels from ``out_level`` up: 1×1 lateral convs, nearest upsampling, 3×3 output conv at ``out_level``.

    The output of ``out_level`` equals that of a full pyramid (lower levels never feed higher ones).
    """

    def __init__(self, in_channels: list[int], width: int) -> None:
        super().__init__()
        self.lateral = nn.ModuleList([nn.Conv2d(c, width, 1) for c in in_channels])
        self.output = nn.Conv2d(width, width, 3, padding=1)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_uniform_(m.weight, a=1)
                nn.init.zeros_(m.bias)  # type: ignore[arg-type]

    def forward(self, feats: list[torch.Tensor]) -> torch.Tensor:
        """``feats`` from ``out_level`` (finest) up to the top → ``(B, width, h, w)`` at ``out_level``."""
        x = self.lateral[-1](feats[-1])
        for i in range(len(feats) - 2, -1, -1):
            lat = self.lateral[i](feats[i])
            x = lat + F.interpolate(x, size=lat.shape[-2:], mode="nearest")
        out: torch.Tensor = self.output(x)
        return out


def lift_points(pcd: torch.Tensor, size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Resize an organized point map ``(M, 3, H, W)`` with NaN holes to ``size``.

    Returns:
        ``(M, 3, h, w)`` positions (0 where invalid) and ``(M, h, w)`` bool validity.
    """
    valid = torch.isfinite(pcd).all(dim=1, keepdim=True)
    filled = torch.where(valid, pcd, torch.zeros((), dtype=pcd.dtype, device=pcd.device))
    w = valid.to(pcd.dtype)
    num = F.interpolate(filled * w, size=size, mode="bilinear", align_corners=False)
    den = F.interpolate(w, size=size, mode="bilinear", align_corners=False)
    ok = den > 1e-6
    pos = torch.where(ok, num / den.clamp_min(1e-6), torch.zeros((), dtype=pcd.dtype, device=pcd.device))
    return pos, ok[:, 0]


class SceneEncoder(nn.Module):
    """Backbone + feature pyramid + 3D lifting (see the module docstring)."""

    def __init__(
        self, backbone: Backbone, width: int, token_level: str, top_level: str, frozen: bool
    ) -> None:
        super().__init__()
        lo, hi = LEVELS.index(token_level), LEVELS.index(top_level)
        if lo > hi:
            raise ValueError(f"feature_level {token_level!r} lies above fpn_top_level {top_level!r}")
        backbone.truncate(top_level)
        self.backbone = backbone
        self.levels = LEVELS[lo : hi + 1]
        self.top_level = top_level
        self.stride = 2 ** (lo + 1)
        self.frozen = frozen
        self.fpn = FeaturePyramid([backbone.channels[i] for i in range(lo, hi + 1)], width)

    def train(self, mode: bool = True) -> SceneEncoder:
        super().train(mode)
        if self.frozen:
            self.backbone.eval()  # frozen BatchNorm statistics
        return self

    def forward(
        self, rgb: torch.Tensor, pcd: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``rgb, pcd (B, ncam, 3, H, W)`` → feats ``(B, N, F)``, pos ``(B, N, 3)``, valid ``(B, N)``."""
        b, ncam = rgb.shape[:2]
        images = rgb.flatten(0, 1)
        if self.frozen:
            with torch.no_grad():
                pyramid = self.backbone(images, self.top_level, self.levels[0])
        else:
            pyramid = self.backbone(images, self.top_level, self.levels[0])
        fmap = self.fpn([pyramid[level] for level in self.levels])  # (B·ncam, F, h, w)
        h, w = fmap.shape[-2:]
        pos, valid = lift_points(pcd.flatten(0, 1).to(fmap.dtype), (h, w))
        feats = fmap.flatten(2).transpose(1, 2).reshape(b, ncam * h * w, -1)
        pos = pos.flatten(2).transpose(1, 2).reshape(b, ncam * h * w, 3)
        return feats, pos, valid.reshape(b, ncam * h * w)
