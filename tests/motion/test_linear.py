"""Property tests of the straight-line planner on random seeded start/goal pairs."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from metadp_deploy.motion import CartesianLimits, PlanningError, plan_linear
from metadp_deploy.motion.rotations import quat_angle, quat_from_rotvec, quat_slerp

LIMITS = CartesianLimits(
    linear_velocity=0.3,
    linear_acceleration=1.5,
    linear_jerk=12.0,
    angular_velocity=1.2,
    angular_acceleration=5.0,
    angular_jerk=50.0,
)


def _random_pose(rng: np.random.Generator) -> np.ndarray:
    pos = rng.uniform(-0.5, 0.5, 3)
    q = rng.normal(size=4)
    return np.concatenate([pos, q / np.linalg.norm(q)])


@given(seed=st.integers(0, 2**32 - 1), scale=st.sampled_from([1e-4, 0.01, 0.3, 1.0]))
def test_random_motion_is_straight_slerped_limited_and_ends_at_goal(seed: int, scale: float) -> None:
    rng = np.random.default_rng(seed)
    start = _random_pose(rng)
    goal = _random_pose(rng)
    goal[:3] = start[:3] + scale * (goal[:3] - start[:3])
    traj = plan_linear(start, goal, LIMITS)
    assert traj.duration > 0
    d = goal[:3] - start[:3]
    u = d / np.linalg.norm(d)
    q0, q1 = start[3:], goal[3:]
    times = np.linspace(0.0, traj.duration, 400)
    h = 1e-4
    prev_s = -1.0
    for t in times:
        smp = traj.sample(float(t))
        rel = smp.position - start[:3]
        off = rel - np.dot(rel, u) * u
        assert np.linalg.norm(off) < 1e-4, "path leaves the straight segment by >= 0.1 mm"
        along = float(np.dot(rel, u))
        assert -1e-9 <= along <= np.linalg.norm(d) + 1e-9
        ref = quat_slerp(q0, q1, smp.s)
        assert math.degrees(quat_angle(ref, smp.quaternion)) < 0.01
        assert smp.s >= prev_s - 1e-12
        prev_s = smp.s
        assert np.linalg.norm(smp.linear_velocity) <= LIMITS.linear_velocity * (1 + 1e-6)
        assert np.linalg.norm(smp.angular_velocity) <= LIMITS.angular_velocity * (1 + 1e-6)
        assert np.linalg.norm(smp.linear_acceleration) <= LIMITS.linear_acceleration * (1 + 1e-6)
        assert np.linalg.norm(smp.angular_acceleration) <= LIMITS.angular_acceleration * (1 + 1e-6)
        if t + h <= traj.duration:
            nxt = traj.sample(float(t + h))
            jerk_lin = np.linalg.norm(nxt.linear_acceleration - smp.linear_acceleration) / h
            jerk_ang = np.linalg.norm(nxt.angular_acceleration - smp.angular_acceleration) / h
            assert jerk_lin <= LIMITS.linear_jerk * (1 + 1e-4)
            assert jerk_ang <= LIMITS.angular_jerk * (1 + 1e-4)
    end = traj.sample(traj.duration)
    np.testing.assert_allclose(end.position, goal[:3], atol=1e-9)
    assert math.degrees(quat_angle(end.quaternion, goal[3:])) < 1e-6
    assert np.linalg.norm(end.linear_velocity) < 1e-9
    assert np.linalg.norm(end.angular_velocity) < 1e-9


def test_velocity_matches_finite_difference_of_position(rng: np.random.Generator) -> None:
    start, goal = _random_pose(rng), _random_pose(rng)
    traj = plan_linear(start, goal, LIMITS)
    h = 1e-5
    for t in np.linspace(0.01, traj.duration - 0.01, 20):
        a, b = traj.sample(float(t - h)), traj.sample(float(t + h))
        np.testing.assert_allclose(
            (b.position - a.position) / (2 * h), traj.sample(float(t)).linear_velocity, atol=1e-5
        )


def test_limit_that_binds_is_reached() -> None:
    # A long pure translation reaches the velocity limit; a pure rotation the angular one.
    start = np.array([0, 0, 0, 0, 0, 0, 1.0])
    goal = np.array([1.0, 0, 0, 0, 0, 0, 1.0])
    traj = plan_linear(start, goal, LIMITS)
    vmax = max(
        np.linalg.norm(traj.sample(float(t)).linear_velocity) for t in np.linspace(0, traj.duration, 500)
    )
    assert vmax == pytest.approx(LIMITS.linear_velocity, rel=1e-3)
    rot = np.concatenate([[0.0, 0, 0], quat_from_rotvec([0, 0, 3.0])])
    traj = plan_linear(start, rot, LIMITS)
    wmax = max(
        np.linalg.norm(traj.sample(float(t)).angular_velocity) for t in np.linspace(0, traj.duration, 500)
    )
    assert wmax == pytest.approx(LIMITS.angular_velocity, rel=1e-3)
    assert np.linalg.norm(traj.sample(traj.duration / 2).position) == 0.0


def test_identical_start_and_goal_gives_zero_duration() -> None:
    pose = np.array([0.1, 0.2, 0.3, 0, 0, 0, 1.0])
    traj = plan_linear(pose, pose, LIMITS)
    assert traj.duration == 0.0
    np.testing.assert_allclose(traj.sample(1.0).pose, pose)


def test_goal_quaternion_sign_does_not_change_the_motion() -> None:
    start = np.array([0, 0, 0, 0, 0, 0, 1.0])
    q = quat_from_rotvec([0.3, 0, 0])
    a = plan_linear(start, np.concatenate([[0.1, 0, 0], q]), LIMITS)
    b = plan_linear(start, np.concatenate([[0.1, 0, 0], -q]), LIMITS)
    assert a.duration == pytest.approx(b.duration)
    assert a.angle == pytest.approx(0.3)


@pytest.mark.parametrize(
    ("pose", "match"),
    [
        (np.array([0, 0, 0, 0, 0, 0, 1.0, 0]), "shape"),
        (np.array([np.nan, 0, 0, 0, 0, 0, 1.0]), "NaN"),
        (np.array([0, 0, 0, 0, 0, 0, 2.0]), "norm"),
    ],
)
def test_malformed_goal_is_refused(pose: np.ndarray, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        plan_linear(np.array([0, 0, 0, 0, 0, 0, 1.0]), pose, LIMITS)


def test_limits_are_validated() -> None:
    with pytest.raises(ValueError, match="linear_velocity"):
        CartesianLimits(linear_velocity=0.0)
    with pytest.raises(ValueError, match="angular_jerk"):
        CartesianLimits(angular_jerk=float("nan"))


def test_planning_error_is_a_runtime_error() -> None:
    assert issubclass(PlanningError, RuntimeError)


def test_brake_stops_on_the_segment_within_limits(rng: np.random.Generator) -> None:
    start, goal = _random_pose(rng), _random_pose(rng)
    traj = plan_linear(start, goal, LIMITS)
    t_brake = 0.4 * traj.duration
    s_at = traj.sample(t_brake).s
    stop = traj.brake(t_brake)
    assert 0 < stop.duration < traj.duration
    first = stop.sample(0.0)
    np.testing.assert_allclose(first.position, traj.sample(t_brake).position, atol=1e-9)
    np.testing.assert_allclose(first.linear_velocity, traj.sample(t_brake).linear_velocity, atol=1e-9)
    end = stop.sample(stop.duration)
    assert np.linalg.norm(end.linear_velocity) < 1e-9
    assert s_at <= end.s <= 1.0
    for t in np.linspace(0, stop.duration, 100):
        smp = stop.sample(float(t))
        assert np.linalg.norm(smp.linear_velocity) <= LIMITS.linear_velocity * (1 + 1e-6)
        assert np.linalg.norm(smp.linear_acceleration) <= LIMITS.linear_acceleration * (1 + 1e-6)
    # A stop after the end is a stationary trajectory at the goal.
    done = traj.brake(traj.duration + 1.0)
    assert done.duration == 0.0
    np.testing.assert_allclose(done.sample(0.0).position, goal[:3], atol=1e-9)


@given(seed=st.integers(0, 2**32 - 1), scale=st.sampled_from([0.0, 1e-4, 0.05, 1.0]))
def test_vectorised_sampling_equals_the_per_sample_poses(seed: int, scale: float) -> None:
    """``sample_poses`` (one vectorised step, what the path IK uses) gives ``sample(t).pose`` to rounding,
    for any motion: translation and rotation, either alone (``scale`` 0: a pure rotation), or none."""
    rng = np.random.default_rng(seed)
    start = _random_pose(rng)
    goal = _random_pose(rng)
    goal[:3] = start[:3] + scale * (goal[:3] - start[:3])
    if seed % 5 == 0:
        goal[3:] = start[3:]  # a pure translation (or, with scale 0, no motion at all)
    traj = plan_linear(start, goal, LIMITS)
    times = np.concatenate([[-0.1, 0.0], np.linspace(0.0, traj.duration, 37), [traj.duration + 0.5]])
    expected = np.array([traj.sample(float(t)).pose for t in times])
    np.testing.assert_allclose(traj.sample_poses(times), expected, rtol=0, atol=2e-15)
    np.testing.assert_array_equal(traj.path_parameters(times), [traj.path(float(t))[0] for t in times])
    s = np.array([0.0, 1e-13, 0.3, 1.0])
    np.testing.assert_allclose(traj.poses_at(s), [traj.pose_at(float(x)) for x in s], rtol=0, atol=2e-15)


def test_a_20_mm_line_at_the_default_limits_plans() -> None:
    """ruckig 0.19 raises RuckigError (not a RuntimeError) for the exact ratios of this line; the planner
    retries with the limits shrunk by 1e-9 instead of letting it escape ``submit`` (it did before)."""
    import ruckig

    start = np.array([-0.3, 0.0, 0.2, 1.0, 0.0, 0.0, 0.0])
    goal = start.copy()
    goal[0] += 0.02
    otg, inp = ruckig.Ruckig(1), ruckig.InputParameter(1)
    inp.current_position, inp.current_velocity, inp.current_acceleration = [0.0], [0.0], [0.0]
    inp.target_position, inp.target_velocity, inp.target_acceleration = [1.0], [0.0], [0.0]
    lim = CartesianLimits()
    d = float(np.linalg.norm(goal[:3] - start[:3]))  # as the planner computes it (0.02 plus rounding)
    inp.max_velocity = [lim.linear_velocity / d]
    inp.max_acceleration = [lim.linear_acceleration / d]
    inp.max_jerk = [lim.linear_jerk / d]
    try:  # the corner case itself (a newer ruckig may plan it: then only the retry is untested here)
        otg.calculate(inp, ruckig.Trajectory(1))
        raw_fails = False
    except ruckig.RuckigError:
        raw_fails = True
    traj = plan_linear(start, goal, lim)
    np.testing.assert_allclose(traj.sample(traj.duration).pose, goal, atol=1e-9)
    assert 0.3 < traj.duration < 0.5
    brake = traj.brake(0.5 * traj.duration)
    assert brake.duration > 0
    assert raw_fails or ruckig.__version__ != "0.19.4"
