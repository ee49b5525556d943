"""Noise schedules and samplers against the reference definitions (Hugging Face diffusers)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch

from metadp_deploy.policy.sampler import make_sampler, timesteps
from metadp_deploy.policy.schedule import Schedule, betas


@pytest.fixture(scope="module")
def diffusers() -> Any:
    return pytest.importorskip("diffusers")


@pytest.mark.parametrize("kind", ["scaled_linear", "squaredcos_cap_v2", "linear"])
@pytest.mark.parametrize("steps", [100, 25])
def test_betas_equal_reference(diffusers: Any, kind: str, steps: int) -> None:
    ref = diffusers.DDPMScheduler(num_train_timesteps=steps, beta_schedule=kind).betas.double().numpy()
    ours = betas(kind, steps)
    assert ours.dtype == np.float64 and ours.shape == (steps,)
    np.testing.assert_array_equal(ours, ref)


def test_scaled_linear_is_not_plain_linear() -> None:
    b = betas("scaled_linear", 100)
    assert b[0] == pytest.approx(1e-4, rel=1e-5) and b[-1] == pytest.approx(0.02, rel=1e-5)
    assert b[50] < 0.5 * (1e-4 + 0.02)  # a square of a linspace lies below the chord


def test_bad_schedule_arguments() -> None:
    with pytest.raises(ValueError, match="kind"):
        betas("cosine", 100)
    with pytest.raises(ValueError, match="num_steps"):
        betas("linear", 0)


def _fake_eps(x: torch.Tensor, t: int) -> torch.Tensor:
    return torch.tanh(x * 0.7 + 0.01 * t)


@pytest.mark.parametrize("kind", ["scaled_linear", "squaredcos_cap_v2"])
@pytest.mark.parametrize("n_steps", [100, 10])
def test_ddpm_chain_equals_reference(diffusers: Any, kind: str, n_steps: int) -> None:
    ref = diffusers.DDPMScheduler(
        num_train_timesteps=100, beta_schedule=kind, prediction_type="epsilon", clip_sample=True
    )
    ref.set_timesteps(n_steps)
    ours = make_sampler("ddpm", Schedule(kind, 100), n_steps)
    assert ours.steps == [int(t) for t in ref.timesteps]
    x_ref = x_ours = torch.randn(4, 6, generator=torch.Generator().manual_seed(0))
    g_ref, g_ours = torch.Generator().manual_seed(1), torch.Generator().manual_seed(1)
    for i, t in enumerate(ours.steps):
        x_ref = ref.step(_fake_eps(x_ref, t), t, x_ref, generator=g_ref).prev_sample
        noise = torch.randn(4, 6, generator=g_ours) if ours.needs_noise(i) else None
        x_ours = ours.step(i, x_ours, _fake_eps(x_ours, t), noise)
    torch.testing.assert_close(x_ours, x_ref, atol=1e-6, rtol=1e-6)


@pytest.mark.parametrize("kind", ["scaled_linear", "squaredcos_cap_v2"])
def test_ddim_chain_equals_reference(diffusers: Any, kind: str) -> None:
    ref = diffusers.DDIMScheduler(
        num_train_timesteps=100,
        beta_schedule=kind,
        prediction_type="epsilon",
        clip_sample=True,
        set_alpha_to_one=True,
    )
    ref.set_timesteps(10)
    ours = make_sampler("ddim", Schedule(kind, 100), 10)
    assert ours.steps == [int(t) for t in ref.timesteps] == timesteps(100, 10)
    x_ref = x_ours = torch.randn(3, 3, generator=torch.Generator().manual_seed(2))
    for i, t in enumerate(ours.steps):
        x_ref = ref.step(_fake_eps(x_ref, t), t, x_ref, eta=0.0).prev_sample
        x_ours = ours.step(i, x_ours, _fake_eps(x_ours, t), None)
    torch.testing.assert_close(x_ours, x_ref, atol=1e-6, rtol=1e-6)


def test_add_noise_matches_reference(diffusers: Any) -> None:
    ref = diffusers.DDPMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2")
    x0 = torch.rand(5, 6) * 2 - 1
    eps = torch.randn(5, 6, generator=torch.Generator().manual_seed(3))
    t = torch.tensor([0, 10, 50, 98, 99])
    torch.testing.assert_close(
        Schedule("squaredcos_cap_v2", 100).add_noise(x0, eps, t), ref.add_noise(x0, eps, t)
    )


def test_ddpm_requires_noise() -> None:
    s = make_sampler("ddpm", Schedule("scaled_linear", 100), 100)
    with pytest.raises(ValueError, match="noise"):
        s.step(0, torch.zeros(1, 3), torch.zeros(1, 3), None)
