"""The controller's calibrated DH table reaches the runtime's IK: a straight-line motion through the real UR
client lands on the commanded TCP pose of an arm whose true geometry is not the nominal UR3.

The emulator's arm is built from a perturbed DH table (a few mm, a few mrad: what a factory calibration
corrects) and publishes that table in its primary-interface KinematicsInfo, as a real controller does. The
error is measured against the emulator's own forward kinematics (the true arm), not what the client reports.
"""

from __future__ import annotations

import time
from collections.abc import Iterator

import numpy as np
import pytest

from metadp_deploy.motion import ArmKinematics, URKinematics
from metadp_deploy.motion.ik import UR3_DH, DHParameters
from metadp_deploy.motion.rotations import quat_angle, quat_from_matrix, quat_from_rotvec, quat_multiply
from metadp_deploy.robots.ur.ur3 import UR3
from metadp_deploy.runtime.arm_state import ArmState
from metadp_deploy.runtime.deployment import kinematics_for_robot
from metadp_deploy.runtime.driver import DriverConfig, DriverCore
from metadp_deploy.runtime.messages import MotionStatus, MotionTarget, Sequencer
from metadp_deploy.sim.ur_emulator import EmulatorConfig, EmulatorPorts, UREmulator

#: The "true" arm: every DH entry off by 2-4 mm or 2-4 mrad.
PERTURBED = UR3_DH.perturbed(
    d=[0.003, 0.002, -0.002, 0.003, -0.003, 0.002],
    a=[0.002, -0.003, 0.003, 0.002, -0.002, 0.002],
    alpha=[0.004, -0.003, 0.003, -0.004, 0.003, -0.002],
    theta=[0.003, -0.004, 0.003, 0.004, -0.002, 0.004],
)


@pytest.fixture
def arm() -> Iterator[tuple[UREmulator, UR3]]:
    cfg = EmulatorConfig(ports=EmulatorPorts.free(), plant="kinematic", dh=PERTURBED)
    with UREmulator(cfg) as emu:
        robot = UR3(emu.client_config(gripper=False, stale_periods=60.0, read_timeout_ms=200))
        robot.connect()
        try:
            yield emu, robot
        finally:
            robot.disconnect()


def _joints(emu: UREmulator) -> np.ndarray:
    with emu.plant.lock:
        return emu.plant.joint_positions()


def _move(emu: UREmulator, robot: UR3, kin: ArmKinematics) -> tuple[float, float]:
    """Run one straight-line motion with ``kin``; the true TCP's (position m, angle rad) error afterwards."""
    statuses: list[MotionStatus] = []
    core = DriverCore(robot, kin, DriverConfig(), on_status=statuses.append)
    for role in core.config.safety.watched_roles:
        core.heartbeat(role)
    core.start()
    try:
        assert core.wait_connected(5.0).state is ArmState.IDLE
        start = robot.read_state().tcp_pose
        goal = start.copy()
        goal[:3] += (0.06, -0.08, -0.05)
        goal[3:] = quat_multiply(quat_from_rotvec(np.array([0.15, -0.2, 0.25])), start[3:])
        target = Sequencer("controller").stamp(MotionTarget(target_id=1, pose=goal, gripper_open=True))
        st = core.submit(target)
        assert st.state == "accepted", st
        deadline = time.monotonic() + 20.0
        while not any(s.state in ("arrived", "holding", "fault") for s in statuses):
            assert time.monotonic() < deadline, statuses
            for role in core.config.safety.watched_roles:
                core.heartbeat(role)
            time.sleep(0.02)
        assert statuses[-1].state == "arrived", statuses[-1]
        # The controller's servoj filter still closes in on the last setpoint: wait until the arm is still.
        q_prev = _joints(emu)
        while True:
            time.sleep(0.05)
            q = _joints(emu)
            if float(np.max(np.abs(q - q_prev))) < 1e-9:
                break
            assert time.monotonic() < deadline, "the arm did not come to rest"
            q_prev = q
        true_tcp = emu.plant.fk(q)
    finally:
        core.close()
    err_p = float(np.linalg.norm(true_tcp[:3, 3] - goal[:3]))
    err_r = quat_angle(quat_from_matrix(true_tcp[:3, :3]), goal[3:])
    return err_p, err_r


def test_the_client_reads_the_controllers_calibrated_table(arm: tuple[UREmulator, UR3]) -> None:
    emu, robot = arm
    assert emu.plant.dh == PERTURBED
    assert isinstance(robot.calibrated_dh, DHParameters)
    assert robot.calibrated_dh == PERTURBED  # every value round-trips the wire exactly (f64)
    kin = kinematics_for_robot(robot)
    assert isinstance(kin, URKinematics) and kin.dh == PERTURBED


def test_calibrated_dh_puts_the_tcp_on_the_commanded_pose(arm: tuple[UREmulator, UR3]) -> None:
    emu, robot = arm
    err_p, err_r = _move(emu, robot, kinematics_for_robot(robot))
    assert err_p < 1e-4, f"TCP {err_p * 1e3:.3f} mm from the commanded pose"
    assert err_r < 1e-3, f"TCP orientation {err_r * 1e3:.3f} mrad off"


def test_nominal_dh_misses_the_commanded_pose_on_a_calibrated_arm(arm: tuple[UREmulator, UR3]) -> None:
    """The same motion planned on the nominal table (the tool fitted at the start, as before) misses by
    about a millimetre: the check above can fail."""
    emu, robot = arm
    lo, hi = robot.joint_limits
    state = robot.read_state()
    nominal = URKinematics("ur3", lower=lo, upper=hi).with_tcp_from_state(state.q, state.tcp_pose)
    err_p, _ = _move(emu, robot, nominal)
    assert err_p > 5e-4, f"nominal kinematics came within {err_p * 1e3:.3f} mm"


@pytest.mark.sim
def test_the_twin_emulator_publishes_and_moves_with_its_perturbed_table() -> None:
    """Behind the emulator the PyBullet twin is built from the perturbed table too: the client reads that
    table and the reported TCP pose is the true arm's."""
    cfg = EmulatorConfig(ports=EmulatorPorts.free(), plant="twin", dh=PERTURBED)
    with UREmulator(cfg) as emu:
        robot = UR3(emu.client_config(gripper=False, stale_periods=60.0, read_timeout_ms=200))
        robot.connect()
        try:
            assert robot.calibrated_dh == PERTURBED
            state = robot.read_state()
            true_tcp = emu.plant.fk(state.q)
            np.testing.assert_allclose(state.tcp_pose[:3], true_tcp[:3, 3], atol=2e-4)
            nominal = URKinematics("ur3", T_flange_tcp=np.linalg.inv(UR3_DH.forward(state.q)) @ true_tcp)
            # the nominal model with the same tool puts the TCP elsewhere: the twin is not the nominal arm
            assert (
                np.linalg.norm(nominal.forward(state.q + 0.3)[:3] - emu.plant.fk(state.q + 0.3)[:3, 3]) > 1e-3
            )
        finally:
            robot.disconnect()
