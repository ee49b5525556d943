"""Keypose diffusion: the training loss and the sampling chain around the MetaDP network.

The keypose is ``x0 = [pos (3, workspace-normalised), rot 6D (6)]`` plus the openness target. Training draws
one ``t ~ U{0..T-1}`` per sample (shared by position and rotation) and ``ε ~ N(0, I_9)``, noises position
and rotation with their own schedules and regresses ε (3D Diffuser Actor: ``30·L1 + 10·L1 + BCE``; MetaDP
Eq. 1: MSE). Sampling starts from pure noise and runs the DDPM chain (or DDIM), encoding the scene once.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import torch
import torch.nn.functional as F

from metadp_deploy.policy.config import DiffusionConfig, LossConfig
from metadp_deploy.policy.model import MetaDPModel, SampleMode, SceneContext
from metadp_deploy.policy.sampler import make_sampler
from metadp_deploy.policy.schedule import Schedule

__all__ = ["Diffusion", "LossTerms", "SampleResult"]


@dataclasses.dataclass
class LossTerms:
    """The scalar loss and its parts (detached floats for logging)."""

    total: torch.Tensor
    pos: float
    rot: float
    open: float


@dataclasses.dataclass
class SampleResult:
    """A sampled keypose batch: ``pos (B, 3)`` normalised, ``rot6d (B, 6)``, ``open_logit (B,)``."""

    pos: torch.Tensor
    rot6d: torch.Tensor
    open_logit: torch.Tensor


class Diffusion:
    """Position and rotation schedules plus loss and sampler (see the module docstring)."""

    def __init__(self, cfg: DiffusionConfig) -> None:
        self.cfg = cfg
        kw = {"beta_start": cfg.beta_start, "beta_end": cfg.beta_end}
        self.pos = Schedule(cfg.pos_schedule, cfg.num_steps, **kw)
        self.rot = Schedule(cfg.rot_schedule, cfg.num_steps, **kw)

    # ---- training ---------------------------------------------------------------------------------

    def noisy_inputs(
        self, x0: torch.Tensor, generator: torch.Generator
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``x0 (B, 9)`` → ``(x_t (B, 9), ε (B, 9), t (B,))`` drawn with ``generator`` (on x0's device)."""
        b = x0.shape[0]
        t = torch.randint(0, self.cfg.num_steps, (b,), generator=generator, device=generator.device).to(
            x0.device
        )
        eps = torch.randn(b, 9, generator=generator, device=generator.device).to(x0)
        x_t = torch.cat(
            [self.pos.add_noise(x0[:, :3], eps[:, :3], t), self.rot.add_noise(x0[:, 3:], eps[:, 3:], t)],
            dim=1,
        )
        return x_t, eps, t

    @staticmethod
    def loss(out: torch.Tensor, eps: torch.Tensor, target_open: torch.Tensor, cfg: LossConfig) -> LossTerms:
        """``out (B, 10)`` of the head vs ``eps (B, 9)`` and ``target_open (B,)`` in {0, 1}."""
        dist = F.l1_loss if cfg.kind == "l1" else F.mse_loss
        out = out.float()
        lp = dist(out[:, :3], eps[:, :3].float())
        lr = dist(out[:, 3:9], eps[:, 3:9].float())
        lo = F.binary_cross_entropy_with_logits(out[:, 9], target_open.float())
        total = cfg.w_pos * lp + cfg.w_rot * lr + cfg.w_open * lo
        return LossTerms(total, float(lp.detach()), float(lr.detach()), float(lo.detach()))

    # ---- sampling ---------------------------------------------------------------------------------

    def sample(
        self,
        model: MetaDPModel,
        ctx: SceneContext | None,
        meta: torch.Tensor,
        *,
        generator: torch.Generator,
        sampler: Literal["ddpm", "ddim"] | None = None,
        steps: int | None = None,
        mode: SampleMode = "cached",
        encode_args: tuple[torch.Tensor, ...] | None = None,
    ) -> SampleResult:
        """Run the reverse chain for a batch.

        Args:
            model: the network (in eval mode for reproducible results).
            ctx: the encoded observation (None only with ``mode = "naive"``).
            meta: ``(B,)`` int64 meta label indices.
            generator: source of the initial and the per-step noise.
            sampler: ``ddpm`` / ``ddim`` (default: the config's).
            steps: number of steps (default: the config's, else T for DDPM and 10 for DDIM).
            mode: ``cached`` (fast path), ``uncached`` (encode once, recompute every key/value per step) or
                ``naive`` (re-encode the observation at every step from ``encode_args``, the arguments of
                :meth:`MetaDPModel.encode`).
        """
        kind = sampler or self.cfg.sampler
        n = steps or self.cfg.inference_steps or (self.cfg.num_steps if kind == "ddpm" else 10)
        s_pos = make_sampler(kind, self.pos, n, clip_sample=self.cfg.clip_sample)
        s_rot = make_sampler(kind, self.rot, n, clip_sample=self.cfg.clip_sample)
        b = meta.shape[0]
        device = meta.device
        gdev = generator.device
        x = torch.randn(b, 9, generator=generator, device=gdev).to(device)
        if mode not in ("cached", "uncached", "naive"):
            raise ValueError(f"mode: expected 'cached', 'uncached' or 'naive', got {mode!r}")
        if mode == "cached":
            if ctx is None:
                raise ValueError("ctx: the cached sampler needs an encoded observation")
            cached_ctx = ctx if ctx.cached else model.prepare_cache(ctx)
            t_all = torch.tensor(s_pos.steps, device=device)
            time_table = model.control.time_part(t_all)  # (S, sites, 2F)
            meta_film = model.control.meta_part(meta)
        out = torch.zeros(b, 10, device=device)
        for i, t in enumerate(s_pos.steps):
            if mode == "cached":
                film = time_table[i][None].expand(b, -1, -1)
                if meta_film is not None:
                    film = film + meta_film
                out = model.head(cached_ctx, x, film)
            else:
                if mode == "naive":
                    if encode_args is None:
                        raise ValueError(
                            "encode_args: the naive sampler re-encodes and needs the observation"
                        )
                    ctx = model.encode(*encode_args)
                if ctx is None:
                    raise ValueError("ctx: the uncached sampler needs an encoded observation")
                tt = torch.full((b,), t, dtype=torch.long, device=device)
                out = model.head(ctx, x, model.control(tt, meta), naive=True)
            noise_pos = noise_rot = None
            if s_pos.needs_noise(i):
                noise_pos = torch.randn(b, 3, generator=generator, device=gdev).to(device)
                noise_rot = torch.randn(b, 6, generator=generator, device=gdev).to(device)
            x = torch.cat(
                [
                    s_pos.step(i, x[:, :3], out[:, :3], noise_pos),
                    s_rot.step(i, x[:, 3:], out[:, 3:9], noise_rot),
                ],
                dim=1,
            )
        return SampleResult(pos=x[:, :3], rot6d=x[:, 3:], open_logit=out[:, 9])
