"""Backbone weight files: CLIP RN50 (state dict, safetensors, TorchScript archive), ResNet, clear errors."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file

from metadp_deploy.policy.backbones import ClipResNet, TorchvisionResNet, build_backbone
from metadp_deploy.policy.config import BackboneConfig


def _clip_state(seed: int = 0) -> dict[str, torch.Tensor]:
    torch.manual_seed(seed)
    net = ClipResNet()
    with torch.no_grad():
        for p in net.parameters():
            p.normal_(0, 0.02)
    return net.state_dict()


def _same(a: torch.nn.Module, state: dict[str, torch.Tensor]) -> bool:
    return all(torch.equal(v, state[k]) for k, v in a.state_dict().items())


def test_clip_state_dict_with_visual_prefix_and_extra_keys(tmp_path: Path) -> None:
    state = _clip_state()
    full = {f"visual.{k}": v for k, v in state.items()}
    full["visual.attnpool.c_proj.weight"] = torch.zeros(3, 3)  # parts of CLIP the trunk does not use
    full["transformer.resblocks.0.attn.in_proj_weight"] = torch.zeros(3, 3)
    path = tmp_path / "clip.pt"
    torch.save({k: v.half() for k, v in full.items()}, path)  # OpenAI ships fp16
    net = build_backbone(BackboneConfig(kind="clip_rn50", weights=str(path)))
    assert _same(net, {k: v.half().float() for k, v in state.items()})
    assert not any(p.requires_grad for p in net.parameters())


def test_clip_safetensors_trunk_only(tmp_path: Path) -> None:
    state = _clip_state(1)
    path = tmp_path / "rn50.safetensors"
    save_file({k: v.contiguous() for k, v in state.items()}, str(path))
    assert _same(build_backbone(BackboneConfig(kind="clip_rn50", weights=str(path))), state)


def test_clip_torchscript_archive(tmp_path: Path) -> None:
    class Clip(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.visual = ClipResNet()

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.visual.features(x, "res2")["res2"]

    model = Clip().eval()
    traced = torch.jit.trace(model, torch.rand(1, 3, 32, 32), check_trace=False)  # type: ignore[no-untyped-call]
    path = tmp_path / "RN50.pt"
    traced.save(str(path))
    net = build_backbone(BackboneConfig(kind="clip_rn50", weights=str(path)))
    assert _same(net, model.visual.state_dict())


def test_clip_without_weights_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match=r"backbone\.weights.*nothing is downloaded"):
        build_backbone(BackboneConfig(kind="clip_rn50"))
    net = build_backbone(BackboneConfig(kind="clip_rn50", random_init=True))
    assert isinstance(net, ClipResNet)


def test_missing_and_wrong_weight_files(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match=r"backbone\.weights.*does not exist"):
        build_backbone(BackboneConfig(kind="resnet18", weights=str(tmp_path / "nope.pth")))
    r18 = TorchvisionResNet(18).state_dict()
    path = tmp_path / "r18.pth"
    torch.save(r18, path)
    with pytest.raises(ValueError, match="lacks"):  # ResNet-18 weights for a ResNet-50
        build_backbone(BackboneConfig(kind="resnet50", weights=str(path)))
    bad = dict(r18)
    bad["conv1.weight"] = torch.zeros(64, 3, 3, 3)
    torch.save(bad, path)
    with pytest.raises(ValueError, match=r"conv1\.weight.*shape"):
        build_backbone(BackboneConfig(kind="resnet18", weights=str(path)))


def test_resnet_torchvision_checkpoint_with_classifier(tmp_path: Path) -> None:
    torch.manual_seed(3)
    state = TorchvisionResNet(18).state_dict()
    full = dict(state)
    full["fc.weight"], full["fc.bias"] = torch.zeros(1000, 512), torch.zeros(1000)
    path = tmp_path / "resnet18.pth"
    torch.save(full, path)
    net = build_backbone(BackboneConfig(kind="resnet18", weights=str(path), frozen=False))
    assert _same(net, state) and all(p.requires_grad for p in net.parameters())
