"""The inference paths of the policy layers give the values of the layers as written.

- :class:`RotaryAttention` projects into the packed head layout with the rotary code folded into its
  weights; here against the plain computation (project, rotate the width layout, split ``d`` channels per
  head, explicit softmax), with odd head dims (rotary pairs straddling heads) and masks, with and without
  autograd (the cached and the rebuilt packed weights).
- The ResNet backbones fold each BatchNorm into its convolution and run channels-last for inference; here
  against the unfolded layers, with non-trivial BatchNorm statistics.
"""

from __future__ import annotations

import pytest
import torch
from torch import nn

from metadp_deploy.policy.attention import (
    RotaryAttention,
    RotaryPositionEncoding3D,
    apply_rotary,
    pack_rope,
)
from metadp_deploy.policy.backbones import ClipResNet, TorchvisionResNet


def _plain(
    attn: RotaryAttention,
    query: torch.Tensor,
    value: torch.Tensor,
    q_rope: tuple[torch.Tensor, torch.Tensor] | None,
    k_rope: tuple[torch.Tensor, torch.Tensor] | None,
    mask: torch.Tensor,
) -> torch.Tensor:
    b, n, f = query.shape
    h = attn.heads
    d = f // h
    q = attn.q_proj(query)
    k, v = attn.kv_proj(value).chunk(2, dim=-1)
    if q_rope is not None and k_rope is not None:
        q, k = apply_rotary(q, q_rope), apply_rotary(k, k_rope)
    q = q.view(b, n, h, d).transpose(1, 2)
    k, v = (t.view(b, -1, h, d).transpose(1, 2) for t in (k, v))
    scores = (q @ k.transpose(-1, -2)) / d**0.5
    scores = scores.masked_fill(~mask[:, None, None, :], float("-inf"))
    out = (scores.softmax(-1) @ v).transpose(1, 2).reshape(b, n, f)
    result: torch.Tensor = attn.out_proj(out)
    return result


@pytest.mark.parametrize(("width", "heads"), [(120, 8), (96, 6), (30, 2), (24, 2), (48, 3)])
@pytest.mark.parametrize("grad", [False, True])
def test_packed_rotary_attention_equals_the_plain_one(width: int, heads: int, grad: bool) -> None:
    torch.manual_seed(0)
    attn = RotaryAttention(width, heads).eval()
    with torch.no_grad():
        attn.out_proj.bias.normal_()
        attn.q_proj.bias.normal_()
        attn.kv_proj.bias.normal_()
    rope = RotaryPositionEncoding3D(width)
    query, value = torch.randn(2, 5, width), torch.randn(2, 9, width)
    pq, pk = torch.rand(2, 5, 3) * 2 - 1, torch.rand(2, 9, 3) * 2 - 1
    mask = torch.rand(2, 9) > 0.3
    mask[:, 0] = True
    with torch.set_grad_enabled(grad):
        want = _plain(attn, query, value, rope(pq), rope(pk), mask)
        for _ in range(2):  # the second call reads the cached packed weights (without autograd)
            kv = attn.project_kv(value, rope(pk))
            got = attn(query, kv, rope(pq), mask)
            torch.testing.assert_close(got, want, atol=2e-6, rtol=1e-5)
            # the packed code gives the same values
            packed = attn.project_kv(value, pack_rope(rope(pk), width, heads))
            got = attn(query, packed, pack_rope(rope(pq), width, heads), mask)
            torch.testing.assert_close(got, want, atol=2e-6, rtol=1e-5)
        # without the rotary code
        got = attn(query, attn.project_kv(value, None), None, mask)
        torch.testing.assert_close(got, _plain(attn, query, value, None, None, mask), atol=2e-6, rtol=1e-5)
    if grad:
        got.sum().backward()
        assert attn.q_proj.weight.grad is not None and attn.kv_proj.weight.grad is not None


def test_packed_weights_follow_parameter_updates() -> None:
    torch.manual_seed(0)
    attn = RotaryAttention(30, 2).eval()
    query, value = torch.randn(1, 3, 30), torch.randn(1, 4, 30)
    mask = torch.ones(1, 4, dtype=torch.bool)
    with torch.no_grad():
        attn(query, attn.project_kv(value, None), None)
        attn.q_proj.weight.mul_(2.0)  # in place: the cache must notice
        attn.load_state_dict({k: v * 0.5 for k, v in attn.state_dict().items()})
        got = attn(query, attn.project_kv(value, None), None)
        torch.testing.assert_close(got, _plain(attn, query, value, None, None, mask), atol=2e-6, rtol=1e-5)


def _randomise_bn(net: nn.Module) -> None:
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, nn.BatchNorm2d):
                assert m.running_mean is not None and m.running_var is not None
                m.running_mean.normal_(0, 0.1, generator=g)
                m.running_var.uniform_(0.5, 2.0, generator=g)
                m.weight.uniform_(0.5, 1.5, generator=g)
                m.bias.normal_(0, 0.1, generator=g)


@pytest.mark.parametrize("name", ["clip_rn50", "resnet18", "resnet50"])
def test_folded_channels_last_backbone_equals_the_layers(name: str) -> None:
    torch.manual_seed(0)
    net = ClipResNet() if name == "clip_rn50" else TorchvisionResNet(18 if name == "resnet18" else 50)
    net.eval()
    _randomise_bn(net)
    x = torch.rand(2, 3, 64, 64)
    with torch.enable_grad():  # autograd on: the layers as written
        want = {k: v.detach() for k, v in net(x, "res5").items()}
    with torch.inference_mode():
        got = net(x, "res5")
        again = net(x, "res5")  # deterministic
    assert sorted(got) == sorted(want)
    for level, ref in want.items():
        scale = float(ref.abs().max())
        torch.testing.assert_close(got[level], ref, atol=1e-5 * scale, rtol=1e-5, msg=level)
        assert torch.equal(again[level], got[level])
        assert got[level].is_contiguous(memory_format=torch.channels_last)
