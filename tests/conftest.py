"""Shared test set-up: deterministic seeds and hypothesis profiles.

Hypothesis profiles: ``fast`` (default, few examples) and ``slow`` (thorough); pick with
``HYPOTHESIS_PROFILE=slow``.
"""

from __future__ import annotations

import os
from collections.abc import Iterator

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


def _stand_in(monkeypatch: pytest.MonkeyPatch, name: str) -> Iterator[object]:
    """Make ``import NAME`` give the stand-in package of ``tests/stand_ins/NAME``; yields the module."""
    import importlib
    import sys
    from pathlib import Path

    monkeypatch.syspath_prepend(str(Path(__file__).parent / "stand_ins"))
    monkeypatch.delitem(sys.modules, name, raising=False)
    module = importlib.import_module(name)
    if not str(getattr(module, "__file__", "")).startswith(str(Path(__file__).parent)):
        raise RuntimeError(f"{name} resolved to {module.__file__}, not the stand-in")
    yield module
    sys.modules.pop(name, None)


@pytest.fixture
def franky_stand_in(monkeypatch: pytest.MonkeyPatch) -> Iterator[object]:
    """Make ``import franky`` give the stand-in of ``tests/stand_ins/franky`` (a Franka arm's library that
    speaks franky 2.0's API; see that folder's README). Returns the stand-in module."""
    yield from _stand_in(monkeypatch, "franky")


@pytest.fixture
def realsense_stand_in(monkeypatch: pytest.MonkeyPatch) -> Iterator[object]:
    """Make ``import pyrealsense2`` give the stand-in of ``tests/stand_ins/pyrealsense2`` (a simulated
    RealSense that speaks pyrealsense2's API; see that folder's README). Returns the stand-in module."""
    yield from _stand_in(monkeypatch, "pyrealsense2")


def _camera_calibration(
    *,
    width: int = 640,
    height: int = 480,
    robot: str = "ur3",
    mode: str = "eye-to-hand",
    position: tuple[float, float, float] = (0.9, -0.1, 0.7),
) -> object:
    """A hand-eye calibration of camera ``front`` (``width`` × ``height``, pinhole K, ``mode``; for
    eye-to-hand the camera at ``position`` in the base frame)."""
    from metadp_deploy.calibration.board import BoardSpec
    from metadp_deploy.calibration.result import CameraCalibration, Intrinsics

    f = 0.94 * width
    K = np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    T[:3, 3] = position
    return CameraCalibration(
        camera="front",
        robot=robot,
        mode=mode,  # type: ignore[arg-type]
        T_camera=T,
        T_target=np.eye(4),
        intrinsics=Intrinsics(K=K, dist=np.zeros(5), width=width, height=height),
        method="PARK",
        date="2026-12-18T00:00:00+00:00",
        id="front-20261218T000000Z",
        board=BoardSpec(),
    )


@pytest.fixture
def make_calibration() -> object:
    """The factory of test calibrations of camera ``front``: ``make_calibration(width=, height=, robot=,
    mode=, position=)`` (640×480 UR3 eye-to-hand by default)."""
    return _camera_calibration


@pytest.fixture
def front_camera(realsense_stand_in: object) -> Iterator[object]:
    """A connected 640×480 RealSense camera ``front`` (the real adapter on the pyrealsense2 stand-in),
    calibrated eye-to-hand 0.9 m in front of the base: the camera source of node-wiring tests."""
    from metadp_deploy.cameras.realsense import RealSenseCamera

    camera = RealSenseCamera("front", calibration=_camera_calibration(), fps=15)  # type: ignore[arg-type]
    camera.connect()
    try:
        yield camera
    finally:
        camera.close()
