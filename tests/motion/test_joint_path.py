"""JointPath: the joints of a motion at the servo period (sampling, interpolation, the watchdog stop)."""

from __future__ import annotations

import numpy as np
import pytest

from metadp_deploy.motion import CartesianLimits, JointPath, LinearTrajectory, URKinematics, plan_linear
from metadp_deploy.motion.joint_path import brake_along, sample_times
from metadp_deploy.runtime.safety import joint_path

Q_UR = np.array([0.1, -1.2, 1.3, -1.5, -1.4, 0.3])
PERIOD = 0.008


def _motion() -> tuple[URKinematics, LinearTrajectory, JointPath]:
    kin = URKinematics("ur3")
    start = kin.forward(Q_UR)
    goal = start.copy()
    goal[:3] += (0.05, -0.04, 0.03)
    traj = plan_linear(start, goal, CartesianLimits(linear_velocity=0.25))
    return kin, traj, joint_path(traj, kin, Q_UR, PERIOD)


def test_sample_times_end_on_the_duration() -> None:
    np.testing.assert_allclose(sample_times(0.02, 0.008), [0.008, 0.016, 0.02])
    np.testing.assert_allclose(sample_times(0.024, 0.008), [0.008, 0.016, 0.024])  # no sliver at the end
    np.testing.assert_allclose(sample_times(0.0, 0.008), [0.008])
    with pytest.raises(ValueError, match="period"):
        sample_times(1.0, 0.0)


def test_path_samples_are_the_ik_of_the_trajectory() -> None:
    kin, traj, path = _motion()
    assert path.duration == pytest.approx(traj.duration)
    for k in (0, 5, len(path.times) // 2, len(path.times) - 1):
        t = float(path.times[k])
        np.testing.assert_array_equal(path.at(t), path.qs[k])  # the servo period: a sample, no interpolation
        np.testing.assert_allclose(kin.forward(path.at(t))[:3], traj.sample(t).position, atol=1e-9)
    np.testing.assert_array_equal(path.at(0.0), Q_UR)
    np.testing.assert_array_equal(path.at(path.duration + 1.0), path.goal)


def test_between_samples_the_path_interpolates() -> None:
    """Another cycle time (here a 2 ms e-Series period on an 8 ms path): linear between samples, and the
    TCP stays within 20 µm of the line (joint-linear chords of 2 mm steps)."""
    kin, traj, path = _motion()
    t = 0.5 * (path.times[10] + path.times[11])
    np.testing.assert_allclose(path.at(float(t)), 0.5 * (path.qs[10] + path.qs[11]))
    np.testing.assert_allclose(path.at(0.5 * PERIOD), 0.5 * (Q_UR + path.qs[0]))
    for tt in np.arange(0.002, path.duration, 0.002):
        err = np.linalg.norm(kin.forward(path.at(float(tt)))[:3] - traj.sample(float(tt)).position)
        assert err < 2e-5


def test_joint_path_validation() -> None:
    with pytest.raises(ValueError, match="increasing"):
        JointPath(np.array([0.1, 0.1]), np.zeros((2, 6)), np.zeros(6))
    with pytest.raises(ValueError, match="qs"):
        JointPath(np.array([0.1, 0.2]), np.zeros((3, 6)), np.zeros(6))
    with pytest.raises(ValueError, match="q_start"):
        JointPath(np.array([0.1]), np.zeros((1, 6)), np.zeros(7))
    with pytest.raises(ValueError, match="NaN"):
        JointPath(np.array([0.1]), np.full((1, 6), np.nan), np.zeros(6))


def test_brake_along_stops_on_the_line_without_ik() -> None:
    kin, traj, path = _motion()
    t = 0.2 * path.duration  # still accelerating: the stop ends well short of the goal
    brake, bpath = brake_along(path, traj, t, PERIOD)
    assert 0 < brake.duration < path.duration
    np.testing.assert_allclose(bpath.q_start, path.at(t))
    for k, tb in enumerate(bpath.times):
        err = np.linalg.norm(kin.forward(bpath.qs[k])[:3] - brake.sample(float(tb)).position)
        assert err < 5e-6, (k, err)
    # it ends at rest short of the goal
    assert np.linalg.norm(kin.forward(bpath.goal)[:3] - traj.goal[:3]) > 1e-3
