"""Hand-eye solve on synthetic views with known ground truth."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from metadp_deploy.calibration.geometry import transform_error
from metadp_deploy.calibration.handeye import (
    ALL_METHODS,
    CalibrationError,
    DegeneratePoseSetError,
    MethodDisagreementError,
    Mode,
    solve_hand_eye,
)

RigFactory = Callable[[Mode], Any]


@pytest.mark.parametrize("mode", ["eye-to-hand", "eye-in-hand"])
def test_solve_meets_accuracy_with_25_views(rig_factory: RigFactory, mode: Mode) -> None:
    rig = rig_factory(mode)
    views = rig.random_views(25, 30.0, seed=7)
    sol = solve_hand_eye(views, mode, rig.K, np.zeros(5))
    dt, dr = transform_error(sol.T_camera, rig.T_camera)
    assert dt < 1.0e-3, f"camera position error {dt * 1e3:.3f} mm"
    assert math.degrees(dr) < 0.1
    tt, tr = transform_error(sol.T_target, rig.T_target)
    assert tt < 2.0e-3 and math.degrees(tr) < 0.2
    assert set(sol.per_method) == set(ALL_METHODS)
    assert sol.view_rms_px.shape == (25,) and float(sol.view_rms_px.max()) < 0.5
    assert np.all(sol.rotation_range_deg >= 30.0)
    assert sol.method.endswith("+refine") or sol.method in ALL_METHODS


def test_eye_to_hand_needs_inverted_fk(rig_factory: RigFactory) -> None:
    """Feeding eye-to-hand views to the eye-in-hand solve gives garbage, so the modes really differ."""
    rig = rig_factory("eye-to-hand")
    views = rig.random_views(12, 30.0, seed=8)
    with pytest.raises(MethodDisagreementError):
        solve_hand_eye(views, "eye-in-hand", rig.K, np.zeros(5), refine=False)


def test_degenerate_pose_set_fails_clearly(rig_factory: RigFactory) -> None:
    rig = rig_factory("eye-to-hand")
    views = rig.random_views(15, 4.0, seed=9)
    with pytest.raises(DegeneratePoseSetError, match=r"rotation range about x .* below 30 deg"):
        solve_hand_eye(views, "eye-to-hand", rig.K, np.zeros(5))


def test_too_few_views(rig_factory: RigFactory) -> None:
    rig = rig_factory("eye-to-hand")
    views = rig.random_views(5, 30.0, seed=10)
    with pytest.raises(CalibrationError, match="too few valid views: 5 < 10"):
        solve_hand_eye(views, "eye-to-hand", rig.K, np.zeros(5))


def test_methods_disagree_on_bad_robot_poses(rig_factory: RigFactory) -> None:
    rig = rig_factory("eye-to-hand")
    views = rig.random_views(15, 30.0, seed=11, robot_noise=(0.01, math.radians(1.0)))
    with pytest.raises(MethodDisagreementError, match="hand-eye methods disagree"):
        solve_hand_eye(views, "eye-to-hand", rig.K, np.zeros(5))


def test_unknown_method_and_mode(rig_factory: RigFactory) -> None:
    rig = rig_factory("eye-to-hand")
    views = rig.random_views(3, 30.0, seed=12)
    with pytest.raises(ValueError, match="mode: expected one of"):
        solve_hand_eye(views, "hand-to-eye", rig.K, np.zeros(5))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"unknown \['BOGUS'\]"):
        solve_hand_eye(views, "eye-to-hand", rig.K, np.zeros(5), methods=("BOGUS",))
