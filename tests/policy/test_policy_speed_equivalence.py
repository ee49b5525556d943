"""The speed work on the policy keeps its outputs: sampled keyposes equal those recorded before it.

``data/keyposes_before_speedup.json`` holds keyposes sampled by the policy code as it was before the
inference speed-ups (head-dim padding, cross-step caches, branch batching), on two small configurations with
deterministic weights and inputs: the ``tiny`` preset (head dim 12) and a deeper one with head dim 15 (rotary
pairs straddle heads, as at the paper's width 120 / 8 heads), each with some invalid (NaN) point-map pixels.
FPS runs on xyz here, so the sampled tokens do not depend on float rounding of the features (feature-space
FPS can flip a pick on a 1e-7 change; tests/policy/test_policy_fps.py covers it).

Regenerate (only with the code before the speed-ups):
``python tests/policy/test_policy_speed_equivalence.py``.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import pytest
import torch

from metadp_deploy.policy.attention import RotaryAttention
from metadp_deploy.policy.batch import prepare_batch
from metadp_deploy.policy.config import ModelConfig, preset
from metadp_deploy.policy.diffusion import Diffusion
from metadp_deploy.policy.language import InstructionBank
from metadp_deploy.policy.model import MetaDPModel
from metadp_deploy.policy.synthetic import SyntheticKeyposeDataset, collate

FIXTURE = Path(__file__).parent / "data" / "keyposes_before_speedup.json"
TOL = 1e-5
CASES = (("ddim", 10, "cached"), ("ddpm", 100, "cached"), ("ddim", 10, "uncached"))


def _configs() -> dict[str, ModelConfig]:
    tiny = dataclasses.replace(preset("tiny").model, fps_space="xyz")
    deep = dataclasses.replace(
        tiny, width=30, heads=2, vl_layers=2, ee_layers=2, cross_layers=2, self_layers=2, branch_layers=2
    )
    return {"tiny_d12": tiny, "deep_d15": deep}


def _sample_all(cfg: ModelConfig) -> dict[str, list[list[float]]]:
    torch.manual_seed(0)
    model = MetaDPModel(cfg).eval()
    with torch.no_grad():  # non-zero control weights so every FiLM path does work
        model.control.time_film.weight.normal_(0, 0.05)
        if model.control.meta_film is not None:
            model.control.meta_film.weight.normal_(0, 0.05)
    ds = SyntheticKeyposeDataset(4, image_size=cfg.image_size, camera_names=cfg.camera_names)
    pb = prepare_batch(collate([ds[i] for i in range(3)]), cfg, InstructionBank(cfg.language))
    pcd = pb.pcd.clone()
    pcd[1, 0, :, :9, :] = float("nan")  # a band of invalid pixels: masked tokens in item 1
    diff = Diffusion(cfg.diffusion)
    out: dict[str, list[list[float]]] = {}
    with torch.inference_mode():
        for sampler, steps, mode in CASES:
            ctx = model.encode(pb.rgb, pcd, pb.lang, pb.lang_mask, pb.ee_pos)
            res = diff.sample(
                model,
                ctx,
                pb.meta,
                generator=torch.Generator().manual_seed(3),
                sampler=sampler,  # type: ignore[arg-type]
                steps=steps,
                mode=mode,  # type: ignore[arg-type]
            )
            kp = torch.cat([res.pos, res.rot6d, res.open_logit[:, None]], dim=1)
            out[f"{sampler}{steps}_{mode}"] = kp.tolist()
    return out


@pytest.mark.parametrize("name", sorted(_configs()))
def test_keyposes_equal_those_before_the_speedups(name: str) -> None:
    want: dict[str, Any] = json.loads(FIXTURE.read_text(encoding="utf-8"))[name]
    got = _sample_all(_configs()[name])
    assert sorted(got) == sorted(want)
    for key, values in want.items():
        torch.testing.assert_close(torch.tensor(got[key]), torch.tensor(values), atol=TOL, rtol=0, msg=key)


if __name__ == "__main__":
    torch.set_num_threads(1)
    FIXTURE.write_text(
        json.dumps({n: _sample_all(c) for n, c in _configs().items()}, indent=1) + "\n", encoding="utf-8"
    )


def _plain_attention(
    attn: RotaryAttention, query: torch.Tensor, value: torch.Tensor, mask: torch.Tensor
) -> torch.Tensor:
    """The attention the old way: ``d`` channels per head, explicit softmax (no padding, no fused kernel)."""
    b, n, f = query.shape
    d = f // attn.heads
    q = attn.q_proj(query).view(b, n, attn.heads, d).transpose(1, 2)
    k, v = (t.view(b, -1, attn.heads, d).transpose(1, 2) for t in attn.kv_proj(value).chunk(2, dim=-1))
    scores = (q @ k.transpose(-1, -2)) / d**0.5
    scores = scores.masked_fill(~mask[:, None, None, :], float("-inf"))
    out = (scores.softmax(-1) @ v).transpose(1, 2).reshape(b, n, f)
    result: torch.Tensor = attn.out_proj(out)
    return result


@pytest.mark.parametrize(("width", "heads"), [(120, 8), (96, 6), (30, 6), (24, 2)])
def test_padded_heads_give_the_attention_of_d_channels(width: int, heads: int) -> None:
    torch.manual_seed(0)
    attn = RotaryAttention(width, heads).eval()
    assert attn.padded_dim % 8 == 0 and attn.padded_dim - attn.head_dim < 8
    query, value = torch.randn(2, 5, width), torch.randn(2, 9, width)
    mask = torch.rand(2, 9) > 0.3
    mask[:, 0] = True
    with torch.no_grad():
        kv = attn.project_kv(value, None)
        assert kv[0].shape == (2, heads, 9, attn.padded_dim)
        assert bool((kv[0][..., attn.head_dim :] == 0).all()) and bool(
            (kv[1][..., attn.head_dim :] == 0).all()
        )
        got = attn(query, kv, None, mask)
        torch.testing.assert_close(got, _plain_attention(attn, query, value, mask), atol=1e-6, rtol=1e-5)


def test_backbone_bottom_level_drops_only_the_lower_levels() -> None:
    """The scene encoder asks only for the levels its pyramid uses; those are the same tensors as before."""
    cfg = preset("tiny").model
    torch.manual_seed(0)
    model = MetaDPModel(cfg).eval()
    images = torch.rand(2, 3, 32, 32)
    with torch.inference_mode():
        full = model.scene.backbone(images, "res4")
        part = model.scene.backbone(images, "res4", "res3")
    assert sorted(full) == ["res1", "res2", "res3", "res4"] and sorted(part) == ["res3", "res4"]
    for level in part:
        assert torch.equal(part[level], full[level])
