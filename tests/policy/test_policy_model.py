"""Shapes through every module, the rotary property, FiLM identity at init, ablations, caching."""

from __future__ import annotations

import dataclasses
from typing import Literal

import pytest
import torch

from metadp_deploy.policy.attention import RotaryAttention, RotaryPositionEncoding3D, apply_rotary
from metadp_deploy.policy.backbones import ClipResNet, SmallCNN, TorchvisionResNet
from metadp_deploy.policy.batch import PreparedBatch
from metadp_deploy.policy.config import ModelConfig
from metadp_deploy.policy.diffusion import Diffusion
from metadp_deploy.policy.encoder import FeaturePyramid, lift_points
from metadp_deploy.policy.fps import farthest_point_sample
from metadp_deploy.policy.model import MetaDPModel


@pytest.mark.parametrize(
    ("backbone", "channels"),
    [
        (lambda: ClipResNet(), (64, 256, 512, 1024, 2048)),
        (lambda: TorchvisionResNet(18), (64, 64, 128, 256, 512)),
        (lambda: TorchvisionResNet(50), (64, 256, 512, 1024, 2048)),
        (lambda: SmallCNN((8, 8, 16, 16, 32)), (8, 8, 16, 16, 32)),
    ],
    ids=["clip_rn50", "resnet18", "resnet50", "small_cnn"],
)
def test_backbone_pyramid_shapes(backbone: object, channels: tuple[int, ...]) -> None:
    net = backbone().eval()  # type: ignore[operator]
    assert net.channels == channels
    with torch.no_grad():
        out = net(torch.rand(1, 3, 64, 64))
    for k, c in enumerate(channels, start=1):
        assert out[f"res{k}"].shape == (1, c, 64 >> k, 64 >> k)


def test_torchvision_resnet_layout() -> None:
    r18, r50 = TorchvisionResNet(18), TorchvisionResNet(50)
    # torchvision's resnet18/50 minus the classifier (fc: 513,000 / 2,049,000 parameters)
    assert sum(p.numel() for p in r18.parameters()) == 11_689_512 - 513_000
    assert sum(p.numel() for p in r50.parameters()) == 25_557_032 - 2_049_000
    keys = set(r50.state_dict())
    assert {
        "conv1.weight",
        "bn1.running_mean",
        "layer1.0.downsample.0.weight",
        "layer4.2.conv3.weight",
    } <= keys


def test_feature_pyramid_top_down() -> None:
    fpn = FeaturePyramid([8, 16, 32], 12)
    feats = [torch.rand(2, 8, 16, 16), torch.rand(2, 16, 8, 8), torch.rand(2, 32, 4, 4)]
    assert fpn(feats).shape == (2, 12, 16, 16)


def test_lift_points_ignores_invalid_pixels() -> None:
    pcd = torch.arange(2 * 3 * 8 * 8, dtype=torch.float32).reshape(2, 3, 8, 8)
    plain = torch.nn.functional.interpolate(pcd, size=(4, 4), mode="bilinear", align_corners=False)
    pos, valid = lift_points(pcd, (4, 4))
    torch.testing.assert_close(pos, plain)  # no holes: plain bilinear resize
    assert bool(valid.all())
    holed = pcd.clone()
    holed[0, :, :2, :2] = float("nan")  # all taps of token (0, 0) of item 0
    pos, valid = lift_points(holed, (4, 4))
    assert not bool(valid[0, 0, 0]) and bool(valid[0, 0, 1]) and bool(valid[1].all())
    assert bool(torch.isfinite(pos).all())


def test_fps_skips_invalid_and_spreads() -> None:
    pts = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [0.1, 0, 0], [5, 5, 5], [0.9, 0, 0]]])
    valid = torch.tensor([[True, True, True, False, True]])
    idx, mask = farthest_point_sample(pts, 3, valid)
    assert idx.tolist() == [[0, 1, 2]] or idx.tolist() == [[0, 1, 4]]
    assert 3 not in idx.tolist()[0] and bool(mask.all())
    idx, mask = farthest_point_sample(pts, 5, valid)
    assert mask.tolist() == [[True, True, True, True, False]]
    with pytest.raises(ValueError, match="no valid"):
        farthest_point_sample(pts, 2, torch.zeros(1, 5, dtype=torch.bool))


def test_rotary_scores_are_translation_invariant() -> None:
    torch.manual_seed(0)
    width = 24
    rope = RotaryPositionEncoding3D(width)
    q, k = torch.randn(1, 5, width), torch.randn(1, 7, width)
    pq, pk = torch.rand(1, 5, 3) * 2 - 1, torch.rand(1, 7, 3) * 2 - 1
    shift = torch.tensor([0.7, -1.3, 2.1])
    base = apply_rotary(q, rope(pq)) @ apply_rotary(k, rope(pk)).transpose(1, 2)
    moved = apply_rotary(q, rope(pq + shift)) @ apply_rotary(k, rope(pk + shift)).transpose(1, 2)
    torch.testing.assert_close(moved, base, atol=1e-4, rtol=1e-4)
    # ...but not invariant to moving only the keys
    other = apply_rotary(q, rope(pq)) @ apply_rotary(k, rope(pk + shift)).transpose(1, 2)
    assert float((other - base).abs().max()) > 1e-2
    # per-head scores of the attention module (head dim 12 is even, so no pair straddles heads)
    attn = RotaryAttention(width, 2)
    outs = []
    for s in (torch.zeros(3), shift):
        kv = attn.project_kv(k, rope(pk + s))
        outs.append(attn(q, kv, rope(pq + s)))
    torch.testing.assert_close(outs[0], outs[1], atol=1e-4, rtol=1e-4)


def test_rotary_layout_per_axis() -> None:
    rope = RotaryPositionEncoding3D(12)  # 4 channels (2 pairs) per axis
    cos, _ = rope(torch.tensor([[[1.0, 0.0, 0.0]]]))
    # x block turns, y/z blocks do not; the first pair turns by 1 rad per unit
    assert cos[0, 0, :4].tolist() != [1.0] * 4 and cos[0, 0, 4:].tolist() == [1.0] * 8
    assert float(cos[0, 0, 0]) == pytest.approx(float(torch.cos(torch.tensor(1.0))))
    with pytest.raises(ValueError, match="multiple of 6"):
        RotaryPositionEncoding3D(20)


def _sites(model: MetaDPModel) -> int:
    return model.control.sites


def test_model_shapes_end_to_end(tiny_cfg: ModelConfig, batch: PreparedBatch) -> None:
    torch.manual_seed(0)
    model = MetaDPModel(tiny_cfg).eval()
    with torch.no_grad():
        ctx = model.encode(*batch.encode_args())
    b = batch.rgb.shape[0]
    n = len(tiny_cfg.camera_names) * tiny_cfg.tokens_per_camera
    assert ctx.feats.shape == (b, n, tiny_cfg.width) and ctx.pos.shape == (b, n, 3)
    assert ctx.fps_feats.shape == (b, n // tiny_cfg.fps_factor, tiny_cfg.width)
    assert ctx.ee is not None and ctx.ee.shape == (b, 1, tiny_cfg.width)
    film = model.control(torch.tensor([0, 5, 50, 99]), batch.meta)
    assert film.shape == (b, _sites(model), 2 * tiny_cfg.width)
    out = model.head(ctx, batch.x0, film)
    assert out.shape == (b, 10) and bool(torch.isfinite(out).all())


def test_control_module_is_identity_at_init(tiny_cfg: ModelConfig, batch: PreparedBatch) -> None:
    torch.manual_seed(0)
    model = MetaDPModel(tiny_cfg).eval()
    film = model.control(torch.tensor([0, 10, 20, 99]), torch.tensor([0, 1, 2, 3]))
    assert bool((film == 0).all())
    with torch.no_grad():
        ctx = model.encode(*batch.encode_args())
        a = model.head(ctx, batch.x0, film)
        other = model.control(torch.tensor([99, 0, 5, 1]), torch.tensor([3, 3, 0, 1]))
        b = model.head(ctx, batch.x0, other)
    torch.testing.assert_close(a, b, atol=0, rtol=0)


def _param_names(cfg: ModelConfig) -> dict[str, int]:
    return {n: p.numel() for n, p in MetaDPModel(cfg).named_parameters()}


def test_ablation_no_meta_removes_exactly_the_meta_parameters(tiny_cfg: ModelConfig) -> None:
    full, ablated = _param_names(tiny_cfg), _param_names(dataclasses.replace(tiny_cfg, use_meta=False))
    removed = set(full) - set(ablated)
    assert removed == {"control.meta_embedding.weight", "control.meta_film.weight", "control.meta_film.bias"}
    assert set(ablated) <= set(full) and all(full[k] == ablated[k] for k in ablated)


def test_ablation_no_ee_token_removes_exactly_the_ee_parameters(tiny_cfg: ModelConfig) -> None:
    full, ablated = _param_names(tiny_cfg), _param_names(dataclasses.replace(tiny_cfg, use_ee_token=False))
    removed = set(full) - set(ablated)
    assert removed and all(
        k == "ee_query" or k.split(".")[0] in ("ee_attn", "ee_ffn", "fuse") for k in removed
    )
    assert {k for k in full if k.startswith(("ee_", "fuse"))} == removed
    assert all(full[k] == ablated[k] for k in ablated)


def _head_at(model: MetaDPModel, batch: PreparedBatch, ee_shift: float) -> torch.Tensor:
    moved = dataclasses.replace(batch, ee_pos=batch.ee_pos + ee_shift)
    ctx = model.encode(*moved.encode_args())
    return model.head(ctx, batch.x0, model.control(torch.tensor([0, 10, 50, 99]), batch.meta))


def test_residual_ee_fusion_starts_without_the_ee_token_and_learns_to_use_it(
    tiny_cfg: ModelConfig, batch: PreparedBatch
) -> None:
    """``ee_fusion = "residual"``: ``traj + MLP([traj; ee])`` with a zero last layer. At initialisation the
    current EE position cannot change the output (the ``mlp`` form's output does change); one optimiser step
    later it does; the parameters are the ``mlp`` form's, name for name."""
    torch.manual_seed(0)
    mlp = MetaDPModel(tiny_cfg).eval()
    torch.manual_seed(0)
    residual = MetaDPModel(dataclasses.replace(tiny_cfg, ee_fusion="residual")).eval()
    assert {n: p.shape for n, p in mlp.named_parameters()} == {
        n: p.shape for n, p in residual.named_parameters()
    }
    with torch.no_grad():
        assert not torch.allclose(_head_at(mlp, batch, 0.0), _head_at(mlp, batch, 0.5))
        torch.testing.assert_close(_head_at(residual, batch, 0.0), _head_at(residual, batch, 0.5))
    opt = torch.optim.SGD(residual.parameters(), lr=0.1)
    _head_at(residual, batch, 0.0).square().sum().backward()  # type: ignore[no-untyped-call]
    opt.step()
    with torch.no_grad():
        assert not torch.allclose(_head_at(residual, batch, 0.0), _head_at(residual, batch, 0.5))


def test_ee_fusion_defaults_to_the_checkpoints_before_it_and_refuses_unknown_forms() -> None:
    from metadp_deploy.config import ConfigError, from_dict

    assert from_dict(ModelConfig, {}).ee_fusion == "mlp"  # a config.json written before the option
    assert from_dict(ModelConfig, {"ee_fusion": "residual"}).ee_fusion == "residual"
    with pytest.raises(ConfigError, match="ee_fusion"):
        from_dict(ModelConfig, {"ee_fusion": "sum"})


@pytest.mark.parametrize("sampler", ["ddpm", "ddim"])
def test_cached_uncached_and_naive_sampling_agree(
    tiny_cfg: ModelConfig, batch: PreparedBatch, sampler: Literal["ddpm", "ddim"]
) -> None:
    torch.manual_seed(0)
    model = MetaDPModel(tiny_cfg).eval()
    # give the control module non-zero weights so t and m matter
    with torch.no_grad():
        model.control.time_film.weight.normal_(0, 0.05)
        assert model.control.meta_film is not None
        model.control.meta_film.weight.normal_(0, 0.05)
    diffusion = Diffusion(tiny_cfg.diffusion)
    steps = 8 if sampler == "ddpm" else 4
    results = {}
    with torch.no_grad():
        modes: tuple[Literal["cached", "uncached", "naive"], ...] = ("cached", "uncached", "naive")
        for mode in modes:
            ctx = None if mode == "naive" else model.encode(*batch.encode_args())
            gen = torch.Generator().manual_seed(7)
            r = diffusion.sample(
                model,
                ctx,
                batch.meta,
                generator=gen,
                sampler=sampler,
                steps=steps,
                mode=mode,
                encode_args=batch.encode_args(),
            )
            results[mode] = torch.cat([r.pos, r.rot6d, r.open_logit[:, None]], dim=1)
    torch.testing.assert_close(results["cached"], results["uncached"], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(results["naive"], results["uncached"], atol=1e-6, rtol=1e-6)


def test_invalid_tokens_do_not_influence_the_output(tiny_cfg: ModelConfig, batch: PreparedBatch) -> None:
    """A scene token without any valid point is masked: changing its image content changes nothing."""
    cfg = dataclasses.replace(tiny_cfg, vl_layers=0)  # language attention updates every token, masked or not
    torch.manual_seed(0)
    model = MetaDPModel(cfg).eval()
    pcd = batch.pcd.clone()
    pcd[:, 0, :, :8, :8] = float("nan")  # top-left 2x2 tokens of camera 0 (stride 4)
    # Convolutions spread any image change over neighbouring tokens, so perturb the token feature itself.
    with torch.no_grad():
        ctx = model.encode(batch.rgb, pcd, batch.lang, batch.lang_mask, batch.ee_pos)
        assert ctx.mask is not None and not bool(ctx.mask[:, 0].any())
        film = model.control(torch.tensor([3, 3, 3, 3]), batch.meta)
        ref = model.head(ctx, batch.x0, film, naive=True)
        ctx.feats[:, 0] += 100.0
        changed = model.head(ctx, batch.x0, film, naive=True)
    torch.testing.assert_close(changed, ref, atol=1e-5, rtol=1e-5)


def test_all_nan_point_map_is_an_error(tiny_cfg: ModelConfig, batch: PreparedBatch) -> None:
    model = MetaDPModel(tiny_cfg).eval()
    pcd = batch.pcd.clone()
    pcd[1] = float("nan")
    with pytest.raises(ValueError, match=r"item\(s\) \[1\]"):
        model.encode(batch.rgb, pcd, batch.lang, batch.lang_mask, batch.ee_pos)


def test_token_crop_masks_the_tokens_outside_the_workspace_like_invalid_depth(
    tiny_cfg: ModelConfig, batch: PreparedBatch
) -> None:
    """``token_crop``: a token whose position lies outside ``[-c, c]³`` is masked exactly as a NaN token is;
    a batch item with no token inside keeps all of its valid tokens (no empty scene)."""
    crop = 1.25
    pcd = batch.pcd.clone()
    pcd[:, 0, :, :8, :8] = 3.0  # the top-left 2x2 tokens of camera 0 (stride 4) lie outside the crop
    pcd[2] = 5.0  # item 2: every token outside
    torch.manual_seed(0)
    cropped = MetaDPModel(dataclasses.replace(tiny_cfg, token_crop=crop)).eval()
    torch.manual_seed(0)
    plain = MetaDPModel(tiny_cfg).eval()
    with torch.no_grad():
        ctx = cropped.encode(batch.rgb, pcd, batch.lang, batch.lang_mask, batch.ee_pos)
        assert ctx.mask is not None
        inside = (ctx.pos.abs() <= crop).all(dim=-1)
        for i in (0, 1, 3):
            assert torch.equal(ctx.mask[i], inside[i])
            assert not bool(ctx.mask[i, 0].any())
        assert bool(ctx.mask[2].all())  # nothing inside: every valid token kept
        ref = plain.encode(batch.rgb, pcd, batch.lang, batch.lang_mask, batch.ee_pos)
        assert ref.mask is None  # without the crop every token of this map is valid
        film = cropped.control(torch.tensor([3, 3, 3, 3]), batch.meta)
        out = cropped.head(ctx, batch.x0, film, naive=True)
    assert bool(torch.isfinite(out).all())


def test_token_crop_must_be_positive(tiny_cfg: ModelConfig) -> None:
    for bad in (0.0, -1.0, float("inf"), float("nan")):
        with pytest.raises(ValueError, match="token_crop"):
            dataclasses.replace(tiny_cfg, token_crop=bad)
