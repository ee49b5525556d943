"""2D image backbones in plain torch (no torchvision), each returning a feature pyramid ``res1..res5``.

All take RGB ``(B, 3, H, W)`` float in [0, 1] and normalise it themselves. Level ``resK`` has stride ``2^K``.

Inference (eval mode, autograd off; a frozen trunk always runs so): each convolution followed by a
BatchNorm runs as one convolution with the BatchNorm folded in, and the ResNets run channels-last (NHWC),
which oneDNN's CPU convolutions prefer; the returned maps are then channels-last too. Same values up to
float rounding; training runs the layers as written.

- :class:`ClipResNet`: CLIP's ``ModifiedResNet`` trunk (RN50: layers 3-4-6-3, width 64; a 3-conv stem,
  anti-aliased strided convolutions by average pooling), CLIP normalisation. Parameter names equal those
  of OpenAI's ``visual.*`` weights, so ``RN50.pt`` loads into it. Channels 64/256/512/1024/2048.
- :class:`TorchvisionResNet`: ResNet-18/50 (v1.5) with torchvision's parameter names, ImageNet
  normalisation. Channels 64/64/128/256/512 (18) and 64/256/512/1024/2048 (50).
- :class:`SmallCNN`: five strided stages of 3×3 convolutions with GroupNorm, for CPU-sized runs.

:func:`build_backbone` builds one from a :class:`~metadp_deploy.policy.config.BackboneConfig` and loads its
weights file. Nothing is downloaded; a missing file is an error naming the option.
"""

from __future__ import annotations

import abc
import logging
import warnings
import zipfile
from collections import OrderedDict
from pathlib import Path
from typing import cast

import torch
import torch.nn.functional as F
from torch import nn

from metadp_deploy.policy.config import BackboneConfig

__all__ = [
    "CLIP_MEAN",
    "CLIP_STD",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "Backbone",
    "ClipResNet",
    "SmallCNN",
    "TorchvisionResNet",
    "build_backbone",
    "conv_bn",
    "load_state_dict_file",
]

logger = logging.getLogger(__name__)

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
LEVELS = ("res1", "res2", "res3", "res4", "res5")


def _inference(module: nn.Module) -> bool:
    """Whether ``module`` runs for inference only: eval mode and autograd off."""
    return not module.training and not torch.is_grad_enabled()


def _folded(conv: nn.Conv2d, bn: nn.BatchNorm2d) -> tuple[torch.Tensor, torch.Tensor]:
    """Weight ``(C_out, C_in, k, k)`` and bias ``(C_out,)`` of ``bn(conv(·))`` in eval mode: ``w·s`` and
    ``β + (b − μ)·s`` with ``s = γ / sqrt(σ² + ε)``, the per-channel factors in float64.

    Built per call and not cached: a cache would hold a second copy of the trunk's weights (about 90 MB
    for RN50), and scaling them costs a fraction of the BatchNorm passes over the activations it saves.
    """
    mean, var = bn.running_mean, bn.running_var
    if mean is None or var is None:
        raise ValueError("BatchNorm without running statistics cannot be folded")
    scale = (var.double() + bn.eps).rsqrt()
    if bn.weight is not None:
        scale = scale * bn.weight.double()
    shift = -mean.double() * scale
    if conv.bias is not None:
        shift = shift + conv.bias.double() * scale
    if bn.bias is not None:
        shift = shift + bn.bias.double()
    dtype = conv.weight.dtype
    return conv.weight * scale.to(dtype)[:, None, None, None], shift.to(dtype)


def conv_bn(conv: nn.Conv2d, bn: nn.BatchNorm2d, x: torch.Tensor) -> torch.Tensor:
    """``bn(conv(x))``; for inference (:func:`_inference`) one convolution with the BatchNorm folded in."""
    if not (_inference(bn) and _inference(conv)):
        out: torch.Tensor = bn(conv(x))
        return out
    w, b = _folded(conv, bn)
    return F.conv2d(x, w, b, conv.stride, conv.padding, conv.dilation, conv.groups)


class Backbone(nn.Module, abc.ABC):
    """Base: normalises the input and returns ``{resK: (B, C_K, H/2^K, W/2^K)}`` up to ``top_level``."""

    channels: tuple[int, int, int, int, int]
    channels_last: bool = False
    """Run channels-last (NHWC) for inference."""

    def __init__(self, mean: tuple[float, float, float], std: tuple[float, float, float]) -> None:
        super().__init__()
        self.register_buffer("mean", torch.tensor(mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std).view(1, 3, 1, 1), persistent=False)

    def normalize(self, rgb: torch.Tensor) -> torch.Tensor:
        mean: torch.Tensor = self.mean  # type: ignore[assignment]
        std: torch.Tensor = self.std  # type: ignore[assignment]
        return (rgb - mean) / std

    @abc.abstractmethod
    def features(
        self, x: torch.Tensor, top_level: str, bottom_level: str = "res1"
    ) -> dict[str, torch.Tensor]:
        """Feature maps by level name (``"res1"`` …), computed up to ``top_level`` only; levels below
        ``bottom_level`` are not returned (nor kept alive while the higher ones are computed)."""

    def forward(
        self, rgb: torch.Tensor, top_level: str = "res5", bottom_level: str = "res1"
    ) -> dict[str, torch.Tensor]:
        x = self.normalize(rgb)
        if self.channels_last and _inference(self):
            x = x.contiguous(memory_format=torch.channels_last)
        return self.features(x, top_level, bottom_level)

    def truncate(self, top_level: str) -> None:
        """Drop the stages above ``top_level`` (never computed; unused parameters would break DDP)."""
        keep = LEVELS.index(top_level) + 1
        for i in range(max(keep, 2), 6):  # res2..res5 are layer1..layer4 / stages[1..4]
            if i > keep:
                self._drop_stage(i)

    def _drop_stage(self, level: int) -> None:
        name = f"layer{level - 1}"
        if hasattr(self, name):
            delattr(self, name)


def _run_layers(
    net: nn.Module, x: torch.Tensor, out: dict[str, torch.Tensor], top_level: str, bottom_level: str
) -> dict[str, torch.Tensor]:
    """Run ``layer1``.. of a ResNet up to ``top_level`` (res2 = layer1, ..., res5 = layer4), keeping the
    levels from ``bottom_level`` up."""
    bottom = LEVELS.index(bottom_level)
    for i in range(2, LEVELS.index(top_level) + 2):
        layer = getattr(net, f"layer{i - 1}", None)
        if layer is None:
            raise ValueError(f"the backbone was truncated below {top_level}")
        x = layer(x)
        out[f"res{i}"] = x
        for level in LEVELS[:bottom]:
            out.pop(level, None)
    return out


# ---- CLIP ModifiedResNet ---------------------------------------------------------------------------


class _ClipBottleneck(nn.Module):
    expansion = 4

    def __init__(self, inplanes: int, planes: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.avgpool: nn.Module = nn.AvgPool2d(stride) if stride > 1 else nn.Identity()
        self.conv3 = nn.Conv2d(planes, planes * self.expansion, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes * self.expansion)
        self.downsample: nn.Sequential | None = None
        if stride > 1 or inplanes != planes * self.expansion:
            self.downsample = nn.Sequential(
                OrderedDict(
                    [
                        ("-1", nn.AvgPool2d(stride)),
                        ("0", nn.Conv2d(inplanes, planes * self.expansion, 1, stride=1, bias=False)),
                        ("1", nn.BatchNorm2d(planes * self.expansion)),
                    ]
                )
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # ReLU and the residual sum in place: the same values, fewer live activations (the trunk is frozen,
        # so no gradient needs the tensors overwritten)
        out = F.relu(conv_bn(self.conv1, self.bn1, x), inplace=True)
        out = F.relu(conv_bn(self.conv2, self.bn2, out), inplace=True)
        out = conv_bn(self.conv3, self.bn3, self.avgpool(out))
        if self.downsample is None:
            out += x
        else:
            pool, conv, bn = self.downsample
            out += conv_bn(cast(nn.Conv2d, conv), cast(nn.BatchNorm2d, bn), pool(x))
        return F.relu(out, inplace=True)


class ClipResNet(Backbone):
    """CLIP's ModifiedResNet visual trunk without the attention pool (RN50 by default)."""

    channels_last = True

    def __init__(self, layers: tuple[int, int, int, int] = (3, 4, 6, 3), width: int = 64) -> None:
        super().__init__(CLIP_MEAN, CLIP_STD)
        self.conv1 = nn.Conv2d(3, width // 2, 3, stride=2, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(width // 2)
        self.conv2 = nn.Conv2d(width // 2, width // 2, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(width // 2)
        self.conv3 = nn.Conv2d(width // 2, width, 3, padding=1, bias=False)
        self.bn3 = nn.BatchNorm2d(width)
        self.avgpool = nn.AvgPool2d(2)
        self._inplanes = width
        self.layer1 = self._make_layer(width, layers[0])
        self.layer2 = self._make_layer(width * 2, layers[1], stride=2)
        self.layer3 = self._make_layer(width * 4, layers[2], stride=2)
        self.layer4 = self._make_layer(width * 8, layers[3], stride=2)
        e = _ClipBottleneck.expansion
        self.channels = (width, width * e, width * 2 * e, width * 4 * e, width * 8 * e)

    def _make_layer(self, planes: int, blocks: int, stride: int = 1) -> nn.Sequential:
        mods: list[nn.Module] = [_ClipBottleneck(self._inplanes, planes, stride)]
        self._inplanes = planes * _ClipBottleneck.expansion
        mods += [_ClipBottleneck(self._inplanes, planes) for _ in range(1, blocks)]
        return nn.Sequential(*mods)

    def features(
        self, x: torch.Tensor, top_level: str, bottom_level: str = "res1"
    ) -> dict[str, torch.Tensor]:
        x = F.relu(conv_bn(self.conv1, self.bn1, x), inplace=True)
        x = F.relu(conv_bn(self.conv2, self.bn2, x), inplace=True)
        out = {"res1": F.relu(conv_bn(self.conv3, self.bn3, x), inplace=True)}
        x = self.avgpool(out["res1"])
        return _run_layers(self, x, out, top_level, bottom_level)


# ---- torchvision-layout ResNet ------------------------------------------------------------------------


def _identity(downsample: nn.Module | None, x: torch.Tensor) -> torch.Tensor:
    """The shortcut of a torchvision block: ``x``, or its ``Sequential(conv, bn)`` projection."""
    if downsample is None:
        return x
    if isinstance(downsample, nn.Sequential) and len(downsample) == 2:
        conv, bn = downsample
        if isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d):
            return conv_bn(conv, bn, x)
    out: torch.Tensor = downsample(x)
    return out


class _BasicBlock(nn.Module):
    expansion = 1

    def __init__(
        self, inplanes: int, planes: int, stride: int = 1, downsample: nn.Module | None = None
    ) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = F.relu(conv_bn(self.conv1, self.bn1, x))
        out = conv_bn(self.conv2, self.bn2, out)
        return F.relu(out + _identity(self.downsample, x))


class _Bottleneck(nn.Module):
    expansion = 4

    def __init__(
        self, inplanes: int, planes: int, stride: int = 1, downsample: nn.Module | None = None
    ) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride=stride, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, planes * 4, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes * 4)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = F.relu(conv_bn(self.conv1, self.bn1, x))
        out = F.relu(conv_bn(self.conv2, self.bn2, out))
        out = conv_bn(self.conv3, self.bn3, out)
        return F.relu(out + _identity(self.downsample, x))


class TorchvisionResNet(Backbone):
    """ResNet-18 or ResNet-50 with torchvision's module names (``conv1``, ``layer1.0.conv1``, ...)."""

    channels_last = True

    def __init__(self, depth: int) -> None:
        super().__init__(IMAGENET_MEAN, IMAGENET_STD)
        block: type[_BasicBlock] | type[_Bottleneck]
        if depth == 18:
            block, layers = _BasicBlock, (2, 2, 2, 2)
        elif depth == 50:
            block, layers = _Bottleneck, (3, 4, 6, 3)
        else:
            raise ValueError(f"depth: expected 18 or 50, got {depth}")
        self.conv1 = nn.Conv2d(3, 64, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        self._inplanes = 64
        self.layer1 = self._make_layer(block, 64, layers[0])
        self.layer2 = self._make_layer(block, 128, layers[1], 2)
        self.layer3 = self._make_layer(block, 256, layers[2], 2)
        self.layer4 = self._make_layer(block, 512, layers[3], 2)
        e = block.expansion
        self.channels = (64, 64 * e, 128 * e, 256 * e, 512 * e)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def _make_layer(
        self, block: type[_BasicBlock] | type[_Bottleneck], planes: int, blocks: int, stride: int = 1
    ) -> nn.Sequential:
        downsample = None
        if stride != 1 or self._inplanes != planes * block.expansion:
            downsample = nn.Sequential(
                nn.Conv2d(self._inplanes, planes * block.expansion, 1, stride=stride, bias=False),
                nn.BatchNorm2d(planes * block.expansion),
            )
        mods: list[nn.Module] = [block(self._inplanes, planes, stride, downsample)]
        self._inplanes = planes * block.expansion
        mods += [block(self._inplanes, planes) for _ in range(1, blocks)]
        return nn.Sequential(*mods)

    def features(
        self, x: torch.Tensor, top_level: str, bottom_level: str = "res1"
    ) -> dict[str, torch.Tensor]:
        out = {"res1": F.relu(conv_bn(self.conv1, self.bn1, x))}
        x = self.maxpool(out["res1"])
        return _run_layers(self, x, out, top_level, bottom_level)


# ---- small CNN ------------------------------------------------------------------------------------


def _groups(c: int) -> int:
    for g in (8, 4, 2):
        if c % g == 0:
            return g
    return 1


class SmallCNN(Backbone):
    """Five stages, each: 3×3 stride-2 conv → GN → ReLU → 3×3 conv → GN → ReLU (ImageNet normalisation)."""

    def __init__(self, channels: tuple[int, int, int, int, int]) -> None:
        super().__init__(IMAGENET_MEAN, IMAGENET_STD)
        self.channels = channels
        stages = []
        cin = 3
        for c in channels:
            stages.append(
                nn.Sequential(
                    nn.Conv2d(cin, c, 3, stride=2, padding=1, bias=False),
                    nn.GroupNorm(_groups(c), c),
                    nn.ReLU(inplace=True),
                    nn.Conv2d(c, c, 3, padding=1, bias=False),
                    nn.GroupNorm(_groups(c), c),
                    nn.ReLU(inplace=True),
                )
            )
            cin = c
        self.stages = nn.ModuleList(stages)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def _drop_stage(self, level: int) -> None:
        self.stages = nn.ModuleList(list(self.stages)[: level - 1])

    def features(
        self, x: torch.Tensor, top_level: str, bottom_level: str = "res1"
    ) -> dict[str, torch.Tensor]:
        out = {}
        if len(self.stages) < LEVELS.index(top_level) + 1:
            raise ValueError(f"the backbone was truncated below {top_level}")
        for i, stage in enumerate(self.stages, start=1):
            if LEVELS.index(top_level) + 1 < i:
                break
            x = stage(x)
            if i > LEVELS.index(bottom_level):
                out[f"res{i}"] = x
        return out


# ---- weights --------------------------------------------------------------------------------------


def load_state_dict_file(path: Path, option: str) -> dict[str, torch.Tensor]:
    """Read a state dict from ``.safetensors``, a ``torch.save`` file or a TorchScript archive (CLIP's
    ``RN50.pt``). ``option`` names the config field in errors."""
    if not path.is_file():
        raise FileNotFoundError(
            f"{option}: weights file {str(path)!r} does not exist (nothing is downloaded; "
            "give the path of a local file)"
        )
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return dict(load_file(str(path)))
    is_jit = False
    if zipfile.is_zipfile(path):
        with zipfile.ZipFile(path) as zf:
            is_jit = any(n.endswith("constants.pkl") for n in zf.namelist())
    if is_jit:
        with warnings.catch_warnings():  # OpenAI's RN50.pt is a TorchScript archive; its loader is deprecated
            warnings.simplefilter("ignore", DeprecationWarning)
            module = torch.jit.load(str(path), map_location="cpu")  # type: ignore[no-untyped-call]
        return {k: v.detach().clone() for k, v in module.state_dict().items()}
    obj = torch.load(str(path), map_location="cpu", weights_only=True)
    if isinstance(obj, dict) and "state_dict" in obj and isinstance(obj["state_dict"], dict):
        obj = obj["state_dict"]
    if not isinstance(obj, dict) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise ValueError(f"{option}: {str(path)!r} does not hold a state dict of tensors")
    return dict(obj)


def _load_into(
    module: nn.Module, state: dict[str, torch.Tensor], prefixes: tuple[str, ...], option: str, path: Path
) -> None:
    own = module.state_dict()
    picked: dict[str, torch.Tensor] = {}
    for prefix in prefixes:
        cand = {
            k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix) and k[len(prefix) :] in own
        }
        if len(cand) > len(picked):
            picked = cand
    missing = sorted(set(own) - set(picked))
    if missing:
        raise ValueError(
            f"{option}: {str(path)!r} lacks {len(missing)} of the {len(own)} backbone tensors "
            f"(e.g. {missing[:3]}); is it the right network?"
        )
    for key, value in picked.items():
        if tuple(value.shape) != tuple(own[key].shape):
            raise ValueError(
                f"{option}: tensor {key!r} in {str(path)!r} has shape {tuple(value.shape)}, "
                f"expected {tuple(own[key].shape)}"
            )
    module.load_state_dict({k: v.float() for k, v in picked.items()}, strict=True)


def build_backbone(cfg: BackboneConfig, *, load_weights: bool = True) -> Backbone:
    """Build the backbone of ``cfg``; with ``load_weights`` read ``cfg.weights`` (required for CLIP unless
    ``random_init``). Frozen backbones get ``requires_grad = False``."""
    backbone: Backbone
    if cfg.kind == "clip_rn50":
        backbone = ClipResNet()
    elif cfg.kind == "resnet18":
        backbone = TorchvisionResNet(18)
    elif cfg.kind == "resnet50":
        backbone = TorchvisionResNet(50)
    elif cfg.kind == "small_cnn":
        backbone = SmallCNN(cfg.channels)
    else:
        raise ValueError(f"backbone.kind: unknown {cfg.kind!r}")
    if load_weights:
        if cfg.weights is not None:
            path = Path(cfg.weights).expanduser()
            state = load_state_dict_file(path, "backbone.weights")
            prefixes = ("visual.", "") if cfg.kind == "clip_rn50" else ("", "backbone.", "model.")
            _load_into(backbone, state, prefixes, "backbone.weights", path)
            logger.info("loaded %s weights from %s", cfg.kind, path)
        elif cfg.kind == "clip_rn50" and not cfg.random_init:
            raise ValueError(
                "backbone.weights: CLIP RN50 needs a local weights file (OpenAI's RN50.pt or a state "
                "dict of its visual trunk); nothing is downloaded. Set backbone.random_init = true "
                "only for benchmarks and tests."
            )
    frozen = cfg.frozen or cfg.kind == "clip_rn50"
    if frozen:
        for p in backbone.parameters():
            p.requires_grad_(False)
    return backbone
