"""UR3 client ↔ controller emulator backed by the twin (PyBullet), end to end on loopback."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest
from numpy.typing import NDArray

from metadp_deploy.robots.base import (
    DeviceAlreadyConnectedError,
    DeviceNotConnectedError,
    RobotCommandError,
    RobotFaultError,
    RobotState,
    StaleStateError,
)
from metadp_deploy.robots.ur import UR3, UR3Config
from metadp_deploy.robots.ur.constants import SafetyMode
from metadp_deploy.robots.ur.dashboard import DashboardError
from metadp_deploy.sim.ur_emulator import EmulatorConfig, EmulatorPorts, UREmulator

pytestmark = pytest.mark.sim

#: Tracking tolerance of the twin behind the emulator for a 0.6 rad/s sine streamed at 125 Hz: every
#: measured joint vector lies within this (rad, max over joints) of one of the 10 targets sent before it (the
#: lag varies with the host's scheduling); after the stream stops the arm settles on the last target within
#: SETTLE_TOL.
TRACKING_TOL = 4e-3
SETTLE_TOL = 1e-3


def wait_for(cond: Callable[[], bool], timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.005)
    return cond()


def client_config(emu: UREmulator, **kw: object) -> UR3Config:
    """Client settings for the emulator's ports. The test machine is a shared 2-core VM that can stall a
    process for 100+ ms, so the stale limit and the program's read timeout are raised (unless overridden)."""
    return emu.client_config(**{"stale_periods": 60.0, "read_timeout_ms": 200, **kw})


@pytest.fixture
def emu() -> Iterator[UREmulator]:
    with UREmulator(EmulatorConfig(ports=EmulatorPorts.free(), unlock_delay=0.3)) as e:
        yield e


@pytest.fixture(params=["python", "native"])
def robot(emu: UREmulator, request: pytest.FixtureRequest) -> Iterator[UR3]:
    """A connected client on each servo stream. The native stream's storm check is off here: the emulator
    runs in this process, and on the loaded test machine it sends frames in bursts (a real controller does
    not); the storm hold is tested in crates/urstream and tests/robots/test_ur3_servo_stream.py."""
    extra = {"servo_stream": request.param, "servo_storm_late": 0} if request.param == "native" else {}
    r = UR3(client_config(emu, **extra))
    r.connect()
    yield r
    r.disconnect()


@pytest.fixture
def python_robot(emu: UREmulator) -> Iterator[UR3]:
    """A connected client on the Python stream (whose wait_state returns only after that frame's setpoint
    went out)."""
    r = UR3(client_config(emu))
    r.connect()
    yield r
    r.disconnect()


def sine(q0: NDArray[np.float64], t: float) -> NDArray[np.float64]:
    out: NDArray[np.float64] = q0 + 0.3 * np.sin(2.0 * t) * np.array([1.0, 0.5, 0.5, 1.0, 1.0, 1.0])
    return out


def stream(
    robot: UR3, q0: NDArray[np.float64], seconds: float
) -> tuple[list[RobotState], list[list[NDArray[np.float64]]]]:
    """Stream the sine for ``seconds``, one step per frame wake-up (a late wake-up slows the sine down
    instead of making it jump). Returns the states and, for each, the targets of the 10 calls before it."""
    states: list[RobotState] = []
    recent: list[list[NDArray[np.float64]]] = []
    sent: list[NDArray[np.float64]] = []
    for n in range(int(seconds / robot.period)):
        s = robot.wait_state()
        states.append(s)
        recent.append(sent[-10:] if sent else [q0])
        target = sine(q0, (n + 1) * robot.period)
        robot.servo_joints(target)
        sent.append(target)
    return states, recent


def test_connect_read_state_and_stream_at_125hz(emu: UREmulator, robot: UR3) -> None:
    assert robot.version == (3, 14) and robot.control_rate_hz == 125.0
    assert robot.program_active and emu.controller.running_program == "metadp_control"
    s = robot.read_state()
    np.testing.assert_allclose(s.q, emu.joint_positions(), atol=1e-4)
    np.testing.assert_allclose(np.linalg.norm(s.tcp_pose[3:]), 1.0)
    np.testing.assert_allclose(s.tcp_pose[:3], emu.plant.tcp_pose()[:3], atol=1e-3)
    assert s.program_running and not s.is_fault
    q0 = s.q.copy()
    states, recent = stream(robot, q0, 2.0)
    errs = [min(float(np.max(np.abs(st.q - t))) for t in ts) for st, ts in zip(states, recent, strict=True)]
    settle = int(0.3 / robot.period)
    assert max(errs[settle:]) < TRACKING_TOL
    # the twin itself (not only the frames) settles on the last target
    last = sine(q0, len(states) * robot.period)
    assert wait_for(lambda: bool(np.max(np.abs(emu.joint_positions() - last)) < SETTLE_TOL), 1.0)
    stats = emu.stats()
    assert stats.protective_stops == 0
    # a sanity bound only (the benchmark measures misses): the 2-core test machine is shared and loaded
    assert stats.missed_servo_cycles <= 0.2 * len(states)
    log = robot.servo_log.arrays()
    # a new target rides the next frame: about one period (the benchmark reports the tail on a quiet machine)
    assert np.nanmedian(log["latency"]) < 1.5 * robot.period


def test_a_target_stored_after_a_frame_is_never_overtaken(emu: UREmulator, python_robot: UR3) -> None:
    """wait_state() returns only after that frame's message went out: a target stored in reply is the one
    the next frame sends, however fast the caller replies (a reply that overtook the pending target left it
    unsent, and the next step then implied a jump of two periods: a UR speed refusal mid-motion)."""
    q0 = python_robot.read_state().q.copy()
    step = np.array([1.0, 0.5, 0.5, 1.0, 1.0, 1.0]) * 1e-4
    target = q0
    for n in range(300):
        python_robot.wait_state()
        sent = python_robot.sent_target
        if n > 0:  # the target stored in reply to the previous frame went out with this frame
            assert sent is not None
            np.testing.assert_array_equal(sent, target)
        target = q0 + (n + 1) * step
        python_robot.servo_joints(target)  # at once: the fastest possible reply


def test_e_series_version_streams_at_500hz() -> None:
    cfg = EmulatorConfig(ports=EmulatorPorts.free(), version="5.9", plant="kinematic")
    # 500 periods (1 s) before a state counts as stale: the shared test machine stalls processes at times
    with UREmulator(cfg) as emu, UR3(client_config(emu, gripper=False, stale_periods=500)) as robot:
        assert robot.control_rate_hz == 500.0
        assert robot.realtime_state is not None and robot.realtime_state.length == 1140
        q0 = robot.read_state().q.copy()
        try:
            stream(robot, q0, 1.0)
        except RobotFaultError as exc:
            raise AssertionError(f"{exc}; emulator: {emu.controller.protective_stop_reason}") from exc
        assert emu.stats().protective_stops == 0


def test_invalid_targets_are_refused_and_nothing_is_sent(emu: UREmulator, robot: UR3) -> None:
    q = robot.read_state().q.copy()
    sent = emu.stats().servoj_calls
    for bad, match in [
        (np.full(6, np.nan), "NaN"),
        (q[:5], "shape"),
        (q + np.array([0, 0, 5.0, 0, 0, 0]), "outside its limits"),
        (q + np.array([0.1, 0, 0, 0, 0, 0]), "speed"),
    ]:
        with pytest.raises(RobotCommandError, match=match):
            robot.servo_joints(bad)
    time.sleep(0.1)
    assert emu.stats().servoj_calls == sent  # the program only ever got keepalives
    with pytest.raises(DeviceAlreadyConnectedError):
        robot.connect()


def test_host_stops_streaming_arm_stops_within_the_timeout(emu: UREmulator) -> None:
    robot = UR3(client_config(emu, read_timeout_ms=100))
    robot.connect()
    try:
        q0 = robot.read_state().q.copy()
        stall = {"on": False}

        def planner(state: RobotState) -> NDArray[np.float64]:
            if stall["on"]:
                time.sleep(0.5)  # the host hangs: nothing is sent for 0.5 s
                stall["on"] = False
            planner.k += 1  # type: ignore[attr-defined]
            step: NDArray[np.float64] = 0.002 * planner.k * np.array([1.0, 0, 0, 0, 0, 0])  # type: ignore[attr-defined]
            return q0 + step

        planner.k = 0  # type: ignore[attr-defined]
        robot.set_servo_callback(planner)
        assert wait_for(lambda: planner.k > 50)  # type: ignore[attr-defined]
        moving = emu.controller.last_sample()
        # 0.25 rad/s as sent; the speed the emulator infers drops when a loaded host answers frames late
        assert moving is not None and moving.qd_target[0] > 0.1
        t_stall = time.monotonic()
        stall["on"] = True
        # stopj(4.0) from 0.25 rad/s takes ~63 ms; read timeout 100 ms
        assert wait_for(lambda: emu.controller.running_program is None, 1.0)
        stopped_after = time.monotonic() - t_stall
        assert stopped_after < 0.1 + 0.25 + 0.1
        s = emu.controller.last_sample()
        assert s is not None and np.all(s.qd_target == 0) and np.max(np.abs(s.qd_actual)) < 0.02
        assert wait_for(lambda: float(np.max(np.abs(emu.plant.joint_velocities()))) < 1e-3, 0.3)
        assert any("read timeout" in m for m in emu.controller.messages)
        # the client notices and reports it; it refuses to stream into a stopped program
        assert wait_for(lambda: not robot.program_active, 2.0)
        assert "read timeout" in robot.program_end_reason
        robot.set_servo_callback(None)
        with pytest.raises(RobotFaultError, match=r"control program not running.*read timeout"):
            robot.servo_joints(robot.read_state().q)
        assert not robot.read_state().program_running
        robot.start_program()  # explicit restart works
        robot.servo_joints(robot.read_state().q)
    finally:
        robot.disconnect()


def test_connection_drop_mid_stream_then_reconnect(emu: UREmulator, robot: UR3) -> None:
    q0 = robot.read_state().q.copy()
    stream(robot, q0, 0.3)
    emu.drop_connections()
    assert wait_for(lambda: not robot.is_connected, 2.0)
    with pytest.raises(DeviceNotConnectedError, match="link lost: realtime connection closed"):
        robot.servo_joints(q0)
    with pytest.raises(DeviceNotConnectedError):
        robot.wait_state()
    reverse = robot.reverse
    assert reverse is not None and not reverse.connected
    sent = reverse.messages_sent
    time.sleep(0.1)
    assert reverse.messages_sent == sent  # nothing further
    assert wait_for(lambda: emu.controller.running_program is None, 2.0)
    robot.disconnect()
    robot.connect()
    assert robot.is_connected and robot.program_active
    q = robot.read_state().q.copy()
    stream(robot, q, 0.3)


def test_speed_violation_protective_stop_is_never_unlocked_automatically(emu: UREmulator) -> None:
    robot = UR3(client_config(emu, check_speed=False))
    robot.connect()
    try:
        q = robot.read_state().q.copy()
        robot.servo_joints(q + np.array([0.2, 0, 0, 0, 0, 0]))  # 25 rad/s in one 8 ms period
        assert wait_for(lambda: robot.read_state().protective_stop, 2.0)
        assert emu.controller.safety_mode == SafetyMode.PROTECTIVE_STOP
        assert (
            robot.realtime_state is not None
            and robot.realtime_state.safety_mode == SafetyMode.PROTECTIVE_STOP
        )
        assert wait_for(lambda: not robot.program_active, 2.0)
        np.testing.assert_allclose(emu.joint_positions(), q, atol=1e-3)  # the jump was never executed
        with pytest.raises(RobotFaultError, match="protective"):
            robot.servo_joints(q)
        with pytest.raises(RobotFaultError, match="protective"):
            robot.start_program()
        time.sleep(0.6)  # longer than the unlock delay: still stopped, nobody unlocked it
        assert robot.read_state().protective_stop
        assert robot.dashboard is not None and robot.dashboard.safety_mode() == SafetyMode.PROTECTIVE_STOP
        robot.unlock_protective_stop()  # the explicit operator command
        assert wait_for(lambda: not robot.read_state().protective_stop, 1.0)
        robot.start_program()
        robot.servo_joints(robot.read_state().q)
    finally:
        robot.disconnect()


def test_unlock_too_early_is_refused(emu: UREmulator, robot: UR3) -> None:
    emu.trigger_protective_stop("test")
    assert wait_for(lambda: robot.read_state().protective_stop, 1.0)
    with pytest.raises(DashboardError, match="Cannot unlock"):
        robot.unlock_protective_stop()


def test_freedrive_through_the_control_program(emu: UREmulator, robot: UR3) -> None:
    q0 = robot.read_state().q.copy()
    with pytest.raises(RuntimeError, match="not in freedrive"):
        emu.guide(q0 + 0.1)
    robot.freedrive(True)
    assert wait_for(lambda: emu.controller.in_freedrive, 1.0)
    with pytest.raises(RobotCommandError, match="freedrive"):
        robot.servo_joints(q0)
    goal = q0 + np.array([0.2, -0.1, 0.1, 0.0, 0.2, 0.3])
    emu.guide(goal)  # the operator moves the arm by hand
    assert wait_for(lambda: np.allclose(robot.read_state().q, goal, atol=2e-3), 3.0)
    time.sleep(0.2)  # the program keeps freedrive alive on keepalives
    assert emu.controller.in_freedrive and robot.program_active
    robot.freedrive(False)
    assert wait_for(lambda: not emu.controller.in_freedrive, 1.0)
    held = robot.read_state().q.copy()
    time.sleep(0.2)
    np.testing.assert_allclose(robot.read_state().q, held, atol=2e-3)
    robot.servo_joints(held)


def test_gripper_close_and_open(emu: UREmulator, robot: UR3) -> None:
    robot.set_gripper(False)
    assert wait_for(lambda: robot.read_state().gripper.width < 0.005, 3.0)
    assert robot.read_state().gripper.is_open is False
    robot.set_gripper(True, width=0.04, force=100.0)
    assert wait_for(lambda: abs(robot.read_state().gripper.width - 0.04) < 0.003, 3.0)
    with pytest.raises(ValueError, match="width"):
        robot.set_gripper(True, width=0.2)
    with pytest.raises(ValueError, match="force"):
        robot.set_gripper(False, force=1000.0)


def test_stop_then_servo_is_refused_until_an_explicit_start(emu: UREmulator, robot: UR3) -> None:
    """No automatic re-arming: after stop() every command raises until start_program()/recover()."""
    robot.stop()
    assert wait_for(lambda: emu.controller.running_program is None, 1.0)
    assert not robot.program_active
    started = emu.controller.stats().programs_started
    with pytest.raises(RobotFaultError, match="not running"):
        robot.servo_joints(robot.read_state().q)
    with pytest.raises(RobotFaultError, match="not running"):
        robot.speed_joints(np.zeros(6))
    time.sleep(0.1)
    assert not robot.program_active and emu.controller.stats().programs_started == started
    robot.start_program()  # the explicit call
    assert robot.program_active
    assert wait_for(lambda: emu.controller.running_program == "metadp_control", 1.0)
    robot.servo_joints(robot.read_state().q)


def test_a_started_program_holds_the_measured_joints(emu: UREmulator, robot: UR3) -> None:
    """start_program() reads the joints and resets every stored setpoint to them: after the arm was moved by
    hand and the program stopped, the new program holds where the arm is and the old setpoint is refused."""
    q0 = robot.read_state().q.copy()
    robot.servo_joints(q0)
    robot.freedrive(True)
    assert wait_for(lambda: emu.controller.in_freedrive, 1.0)
    moved = q0 + np.array([0.3, -0.2, 0.2, 0.3, 0.3, 0.3])
    emu.guide(moved)  # the operator moves the arm by hand
    assert wait_for(lambda: np.allclose(robot.read_state().q, moved, atol=2e-3), 5.0)
    robot.stop()
    assert wait_for(lambda: not robot.program_active, 1.0)
    robot.start_program()
    time.sleep(0.3)
    np.testing.assert_allclose(robot.read_state().q, moved, atol=3e-3)
    with pytest.raises(RobotCommandError, match="over its limit"):
        robot.servo_joints(q0)  # the setpoint stored before the stop: far from the arm, refused
    robot.servo_joints(robot.read_state().q)
    time.sleep(0.1)
    assert emu.controller.stats().protective_stops == 0
    assert emu.controller.stats().max_implied_speed_ratio < 1.0


def test_speedj_has_a_deadline(emu: UREmulator, robot: UR3) -> None:
    """A speedj that is not renewed decelerates to rest within duration + |qd| / a."""
    robot.speed_joints(np.array([0.5, 0, 0, 0, 0, 0]), duration=0.1)
    t0 = time.monotonic()
    bound = 0.1 + 0.5 / robot.config.speedj_acceleration
    assert wait_for(lambda: abs(robot.read_state().qd[0]) > 0.05, 1.0)
    assert wait_for(lambda: float(np.max(np.abs(emu.plant.joint_velocities()))) < 1e-3, 3.0)
    took = time.monotonic() - t0
    assert took < bound + 1.0, f"at rest only after {took:.2f} s (bound {bound:.2f} s)"
    assert robot.program_active


def test_gripper_poller_marks_stale_and_reconnects(emu: UREmulator, robot: UR3) -> None:
    assert wait_for(lambda: not robot.read_state().gripper.stale, 2.0)
    emu._servers["robotiq"].drop_clients()  # the gripper's connection breaks (the others stay)
    assert wait_for(lambda: robot.gripper_errors > 0, 3.0)
    # marked before the error is counted; the next state frame carries it (the retry waits 0.5 s)
    assert wait_for(lambda: robot.read_state().gripper.stale, 0.4)
    assert wait_for(lambda: not robot.read_state().gripper.stale, 5.0)  # reconnected
    robot.set_gripper(False)
    assert wait_for(lambda: robot.read_state().gripper.width < 0.005, 3.0)


def test_not_connected_errors() -> None:
    robot = UR3(UR3Config(realtime_port=1, primary_port=1, secondary_port=1, connect_timeout=0.5))
    with pytest.raises(DeviceNotConnectedError, match="not connected"):
        robot.read_state()
    with pytest.raises(ConnectionError, match="cannot connect"):
        robot.connect()
    assert not robot.is_connected


def test_speedj_hold_and_stop_through_the_program(emu: UREmulator, robot: UR3) -> None:
    q0 = robot.read_state().q.copy()
    with pytest.raises(RobotCommandError, match="over its limit"):
        robot.speed_joints(np.array([5.0, 0, 0, 0, 0, 0]))
    robot.speed_joints(np.array([0.3, 0, 0, 0, 0, 0]), duration=1.0)
    assert wait_for(lambda: robot.read_state().q[0] > q0[0] + 0.05, 2.0)
    assert robot.read_state().qd[0] == pytest.approx(0.3, abs=0.05)
    robot.stop()  # brakes and ends the program
    assert wait_for(lambda: float(np.max(np.abs(emu.plant.joint_velocities()))) < 1e-3, 1.0)
    assert robot.program_end_reason == "stopped by the host"
    robot.stop()  # nothing of ours runs: sends a one-line stopj program, which runs and ends
    assert wait_for(lambda: emu.controller.stats().programs_started == 2, 1.0)
    with pytest.raises(RobotFaultError, match="not running"):
        robot.servo_joints(robot.read_state().q)  # never restarted by itself
    robot.start_program()
    robot.servo_joints(robot.read_state().q)
    held = robot.read_state().q.copy()
    robot.hold()
    time.sleep(0.2)
    assert robot.program_active  # keepalives keep it running
    np.testing.assert_allclose(robot.read_state().q, held, atol=1e-3)


def test_power_on_through_the_dashboard_on_connect() -> None:
    cfg = EmulatorConfig(ports=EmulatorPorts.free(), plant="kinematic", powered=False)
    with UREmulator(cfg) as emu:
        # without power_on the program cannot start, and the error carries the controller's message
        with pytest.raises(ConnectionError, match="POWER_OFF"):
            UR3(client_config(emu, gripper=False, program_connect_timeout=0.5)).connect()
        with UR3(client_config(emu, gripper=False, power_on=True)) as robot:
            assert robot.program_active
            assert robot.dashboard is not None and robot.dashboard.robot_mode().name == "RUNNING"


def test_stale_state_is_detected_when_frames_stop(emu: UREmulator) -> None:
    robot = UR3(client_config(emu, stale_periods=12.0, gripper=False))  # stale after 96 ms
    robot.connect()
    try:
        robot.read_state()
        with emu.plant.lock:  # the controller's clock cannot step the plant: no frames for 0.5 s
            time.sleep(0.5)
            with pytest.raises(StaleStateError, match="old"):
                robot.read_state()
            with pytest.raises(StaleStateError, match="no state frame within"):
                robot.wait_state(timeout=0.05)
        robot.wait_state(timeout=1.0)  # frames resume
        assert robot.is_connected
    finally:
        robot.disconnect()
