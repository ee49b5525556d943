"""Diffusion noise schedules: the betas of the widely used reference definitions (Hugging Face diffusers).

- ``scaled_linear``: ``β_t = (linspace(√β_start, √β_end, T))²`` computed in float32 (this, not the plain
  linear formula printed in the MetaDP paper, is what 3D Diffuser Actor trains with).
- ``linear``: ``β_t = linspace(β_start, β_end, T)`` in float32.
- ``squaredcos_cap_v2``: the GLIDE cosine schedule, ``ᾱ(s) = cos²((s + 0.008)/1.008 · π/2)``,
  ``β_i = min(1 − ᾱ((i+1)/T)/ᾱ(i/T), 0.999)``, computed in float64 then rounded to float32.

Every function returns the float32 values (as ``float64`` numpy arrays for :func:`betas`) so that the
sampler's arithmetic matches the reference schedulers step for step.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
import torch
from numpy.typing import NDArray

__all__ = ["SCHEDULES", "Schedule", "alphas_cumprod", "betas"]

ScheduleKind = Literal["scaled_linear", "linear", "squaredcos_cap_v2"]
SCHEDULES: tuple[str, ...] = ("scaled_linear", "linear", "squaredcos_cap_v2")


def _betas_torch(kind: str, num_steps: int, beta_start: float, beta_end: float) -> torch.Tensor:
    if isinstance(num_steps, bool) or not isinstance(num_steps, int) or num_steps < 1:
        raise ValueError(f"num_steps: expected an int >= 1, got {num_steps!r}")
    if kind == "scaled_linear":
        return torch.linspace(beta_start**0.5, beta_end**0.5, num_steps, dtype=torch.float32) ** 2
    if kind == "linear":
        return torch.linspace(beta_start, beta_end, num_steps, dtype=torch.float32)
    if kind == "squaredcos_cap_v2":

        def alpha_bar(s: float) -> float:
            return math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2

        values = [
            min(1 - alpha_bar((i + 1) / num_steps) / alpha_bar(i / num_steps), 0.999)
            for i in range(num_steps)
        ]
        return torch.tensor(values, dtype=torch.float32)
    raise ValueError(f"kind: expected one of {list(SCHEDULES)}, got {kind!r}")


def betas(
    kind: str, num_steps: int, *, beta_start: float = 1e-4, beta_end: float = 0.02
) -> NDArray[np.float64]:
    """The ``(num_steps,)`` betas of schedule ``kind`` (float32 values, returned as float64).

    Args:
        kind: ``scaled_linear``, ``linear`` or ``squaredcos_cap_v2``.
        num_steps: number of training timesteps T.
        beta_start / beta_end: range of the linear-type schedules (ignored by the cosine one).
    """
    return _betas_torch(kind, num_steps, beta_start, beta_end).numpy().astype(np.float64)


def alphas_cumprod(
    kind: str, num_steps: int, *, beta_start: float = 1e-4, beta_end: float = 0.02
) -> torch.Tensor:
    """``ᾱ_t = Π_{s<=t} (1 − β_s)``, ``(num_steps,)`` float32 (cumulative product in float32)."""
    return torch.cumprod(1.0 - _betas_torch(kind, num_steps, beta_start, beta_end), dim=0)


class Schedule:
    """One noise schedule with the quantities training and sampling need (float32 tensors on the CPU).

    Attributes:
        kind: the schedule name.
        num_steps: T.
        betas: ``(T,)``.
        alphas_cumprod: ``(T,)``.
    """

    def __init__(
        self, kind: str, num_steps: int, *, beta_start: float = 1e-4, beta_end: float = 0.02
    ) -> None:
        self.kind = kind
        self.num_steps = num_steps
        self.betas = _betas_torch(kind, num_steps, beta_start, beta_end)
        self.alphas_cumprod = torch.cumprod(1.0 - self.betas, dim=0)

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Forward process ``x_t = √ᾱ_t·x0 + √(1−ᾱ_t)·ε`` for ``x0, noise (B, D)`` and ``t (B,)`` int64."""
        ac = self.alphas_cumprod.to(x0.device)[t].to(x0.dtype)
        return ac.sqrt()[:, None] * x0 + (1 - ac).sqrt()[:, None] * noise
