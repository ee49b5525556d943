"""Reverse diffusion: DDPM (full chain by default) and DDIM (fewer, deterministic steps).

Both follow the reference schedulers of Hugging Face diffusers exactly (ε-prediction, x̂0 clipped to
[-1, 1], DDPM variance ``fixed_small``, DDIM ``eta = 0`` with ``ᾱ_prev = 1`` at the end, "leading" timestep
spacing), so a chain here equals a chain of ``DDPMScheduler``/``DDIMScheduler`` given the same model outputs
and noise draws. Position and rotation have separate schedules but share the timesteps.
"""

from __future__ import annotations

import abc
import dataclasses
from typing import Literal

import numpy as np
import torch

from metadp_deploy.policy.schedule import Schedule

__all__ = ["DDIMSampler", "DDPMSampler", "Sampler", "make_sampler", "timesteps"]


def timesteps(num_train_steps: int, num_inference_steps: int) -> list[int]:
    """The "leading" spacing: ``[k·(T // S) for k in S-1..0]``, e.g. T=100, S=10 → 90, 80, ..., 0."""
    if not 1 <= num_inference_steps <= num_train_steps:
        raise ValueError(f"steps: expected 1..{num_train_steps}, got {num_inference_steps}")
    ratio = num_train_steps // num_inference_steps
    return [int(v) for v in (np.arange(0, num_inference_steps) * ratio).round()[::-1]]


@dataclasses.dataclass
class Sampler(abc.ABC):
    """Base class: ``timesteps`` to visit and a ``step`` that maps ``(x_t, ε̂) → x_{t_prev}``."""

    schedule: Schedule
    steps: list[int]
    clip_sample: bool = True

    def __post_init__(self) -> None:
        self._ac = self.schedule.alphas_cumprod

    def prev(self, index: int) -> int:
        """The timestep after ``steps[index]`` (−1 at the end of the chain)."""
        return self.steps[index + 1] if index + 1 < len(self.steps) else -1

    def needs_noise(self, index: int) -> bool:
        """Whether step ``index`` draws fresh Gaussian noise."""
        return False

    @abc.abstractmethod
    def step(
        self, index: int, sample: torch.Tensor, eps: torch.Tensor, noise: torch.Tensor | None
    ) -> torch.Tensor:
        """One reverse step for ``sample, eps (B, D)``; ``noise (B, D)`` when :meth:`needs_noise`."""

    def _x0(self, sample: torch.Tensor, eps: torch.Tensor, a_t: torch.Tensor) -> torch.Tensor:
        x0 = (sample - (1 - a_t) ** 0.5 * eps) / a_t**0.5
        return x0.clamp(-1.0, 1.0) if self.clip_sample else x0


class DDPMSampler(Sampler):
    """Ancestral DDPM sampling (``variance_type = fixed_small``)."""

    def needs_noise(self, index: int) -> bool:
        return self.steps[index] > 0

    def step(
        self, index: int, sample: torch.Tensor, eps: torch.Tensor, noise: torch.Tensor | None
    ) -> torch.Tensor:
        t, prev_t = self.steps[index], self.prev(index)
        a_t = self._ac[t]
        a_prev = self._ac[prev_t] if prev_t >= 0 else torch.tensor(1.0)
        b_t, b_prev = 1 - a_t, 1 - a_prev
        cur_alpha = a_t / a_prev
        cur_beta = 1 - cur_alpha
        x0 = self._x0(sample, eps, a_t)
        c0 = (a_prev**0.5 * cur_beta) / b_t
        ct = cur_alpha**0.5 * b_prev / b_t
        out = c0.to(sample) * x0 + ct.to(sample) * sample
        if t > 0:
            if noise is None:
                raise ValueError("noise: DDPM needs a noise draw at every step with t > 0")
            var = torch.clamp(b_prev / b_t * cur_beta, min=1e-20)
            out = out + (var**0.5).to(sample) * noise
        return out


class DDIMSampler(Sampler):
    """Deterministic DDIM (``eta = 0``; ``ᾱ`` of the step after the last is 1)."""

    def step(
        self, index: int, sample: torch.Tensor, eps: torch.Tensor, noise: torch.Tensor | None
    ) -> torch.Tensor:
        t = self.steps[index]
        prev_t = t - self.schedule.num_steps // len(self.steps)
        a_t = self._ac[t]
        a_prev = self._ac[prev_t] if prev_t >= 0 else torch.tensor(1.0)
        x0 = self._x0(sample, eps, a_t)
        return (a_prev**0.5).to(sample) * x0 + ((1 - a_prev) ** 0.5).to(sample) * eps


def make_sampler(
    kind: Literal["ddpm", "ddim"], schedule: Schedule, steps: int, *, clip_sample: bool = True
) -> Sampler:
    """A sampler of ``kind`` over ``steps`` timesteps of ``schedule`` ("leading" spacing)."""
    ts = timesteps(schedule.num_steps, steps)
    if kind == "ddpm":
        return DDPMSampler(schedule, ts, clip_sample)
    if kind == "ddim":
        return DDIMSampler(schedule, ts, clip_sample)
    raise ValueError(f"sampler: expected 'ddpm' or 'ddim', got {kind!r}")
