"""Shared test set-up: deterministic seeds and hypothesis profiles.

Hypothesis profiles: ``fast`` (default, few examples) and ``slow`` (thorough); pick with
``HYPOTHESIS_PROFILE=slow``.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
from hypothesis import HealthCheck, settings

settings.register_profile(
    "fast", max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
settings.register_profile("slow", max_examples=500, deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "fast"))


@pytest.fixture
def rng() -> np.random.Generator:
    """A numpy generator with a fixed seed (each test gets a fresh one)."""
    return np.random.default_rng(12345)
