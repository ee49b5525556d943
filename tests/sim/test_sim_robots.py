"""Twin robots behind metadp_deploy.robots.base.Robot: lifecycle, lock-step clock, refused commands."""

from __future__ import annotations

import time

import numpy as np
import pytest

from metadp_deploy.robots.base import DeviceAlreadyConnectedError, DeviceNotConnectedError, RobotCommandError
from metadp_deploy.sim.robots import SimPanda, SimUR3, make_sim_robot

pytestmark = pytest.mark.sim


def test_lock_step_clock_and_servo() -> None:
    with SimUR3() as robot:
        assert robot.is_connected and robot.dof == 6 and robot.control_rate_hz == 125.0
        s0 = robot.read_state()
        s1 = robot.wait_state()
        assert s1.controller_time == pytest.approx(s0.controller_time + 0.008)
        q = s1.q.copy()
        for k in range(1, 101):
            q[0] = s1.q[0] + 0.002 * k  # 0.25 rad/s
            robot.servo_joints(q)
            state = robot.wait_state()
        assert state.q[0] == pytest.approx(q[0], abs=2e-3)
        assert state.tcp_pose.shape == (7,)
        assert np.linalg.norm(state.tcp_pose[3:]) == pytest.approx(1.0)
        np.testing.assert_allclose(state.tcp_pose[:3], robot.plant.fk(state.q)[:3, 3], atol=1e-6)
    assert not robot.is_connected
    assert robot.world.closed  # it owned its world


def test_refused_commands_leave_the_robot_running() -> None:
    with SimPanda() as robot:
        state = robot.wait_state()
        q = state.q.copy()
        for bad, msg in (
            (np.full(7, np.nan), "NaN"),
            (np.zeros(6), r"shape \(7,\)"),
            (q + np.array([0, 0, 0, 5.0, 0, 0, 0]), "joint 3 target"),
            (q + np.array([0.1, 0, 0, 0, 0, 0, 0]), "jumps 0.1000 rad in one period"),
        ):
            with pytest.raises(RobotCommandError, match=msg):
                robot.servo_joints(bad)
        with pytest.raises(RobotCommandError, match="gripper force"):
            robot.set_gripper(False, force=500.0)
        with pytest.raises(RobotCommandError, match="gripper width"):
            robot.set_gripper(True, width=0.5)
        for _ in range(10):
            after = robot.wait_state()
        np.testing.assert_allclose(after.q, q, atol=1e-3)  # nothing was applied
        for _ in range(200):  # a driver may repeat the gripper command every cycle
            robot.set_gripper(False, width=0.02)
            after = robot.wait_state()
        assert after.gripper.width == pytest.approx(0.02, abs=1e-3) and not after.gripper.is_open
        with pytest.raises(DeviceAlreadyConnectedError):
            robot.connect()


def test_not_connected_and_unknown_names() -> None:
    robot = SimUR3()
    try:
        with pytest.raises(DeviceNotConnectedError):
            robot.read_state()
        with pytest.raises(DeviceNotConnectedError):
            robot.servo_joints(np.zeros(6))
        lo, hi = robot.joint_limits  # readable while disconnected
        assert lo.shape == (6,) and hi[2] == pytest.approx(np.pi)
    finally:
        robot.disconnect()
    with pytest.raises(ValueError, match="unknown twin robot 'sim-kuka'"):
        make_sim_robot("sim-kuka")
    with pytest.raises(ValueError, match="whole multiple"):
        SimUR3(control_rate_hz=300.0)


def test_realtime_mode_paces_by_the_wall_clock() -> None:
    with SimUR3(control_rate_hz=125.0, realtime=True) as robot:
        robot.wait_state()
        t0 = time.monotonic()
        for _ in range(25):
            robot.wait_state()
        elapsed = time.monotonic() - t0
    # never faster than the wall clock (slower only when the shared machine cannot keep up)
    assert 0.19 <= elapsed < 2.0


def test_stop_holds_the_measured_pose() -> None:
    with SimUR3(control_rate_hz=500.0) as robot:
        q = robot.wait_state().q.copy()
        for _ in range(1, 50):
            q[1] += 0.002
            robot.servo_joints(q)
            robot.wait_state()
        robot.stop()
        held = robot.wait_state().q
        for _ in range(100):
            last = robot.wait_state().q
        np.testing.assert_allclose(last, held, atol=3e-3)


def test_repeated_close_commands_still_detect_the_object() -> None:
    with SimPanda() as robot:
        tcp = robot.read_state().tcp_pose
        robot.world.add_box((0.015, 0.015, 0.015), tcp)  # a fixed 30 mm block between the fingers
        for _ in range(250):
            robot.set_gripper(False, force=30.0)
            state = robot.wait_state()
        assert state.gripper.object_detected
        assert state.gripper.width == pytest.approx(0.03, abs=2e-3)
