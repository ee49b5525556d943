"""The UR3 servo streams (Python and native) on the trajectory path, against the controller emulator on
loopback; the native stream's own rules (sampling parity, GIL-free sending, faults)."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest
from numpy.typing import NDArray

# The extension always carries the native stream: an old build fails here (ImportError), it is never skipped.
from metadp_deploy._pointproc import ur_sample_trajectory
from metadp_deploy.robots.base import DeviceNotConnectedError, RobotCommandError, RobotFaultError
from metadp_deploy.robots.ur import UR3, UR3Config
from metadp_deploy.robots.ur.constants import UR3_JOINT_LOWER, UR3_JOINT_UPPER, UR3_VELOCITY_LIMITS
from metadp_deploy.robots.ur.native_stream import NativeServoStream
from metadp_deploy.robots.ur.servo_stream import ServoLimits, sample_trajectory
from metadp_deploy.sim.ur_emulator import EmulatorConfig, EmulatorPorts, UREmulator

pytestmark = pytest.mark.sim

PERIOD = 0.002  # e-Series


def wait_for(cond: Callable[[], bool], timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.005)
    return cond()


def limits(step: float = 0.01) -> ServoLimits:
    return ServoLimits(UR3_JOINT_LOWER.copy(), UR3_JOINT_UPPER.copy(), np.full(6, step))


def native_sample(times: NDArray[np.float64], q: NDArray[np.float64], lim: ServoLimits) -> NDArray:
    return np.asarray(
        ur_sample_trajectory(
            np.ascontiguousarray(times), np.ascontiguousarray(q), PERIOD, lim.lower, lim.upper, lim.max_step
        )
    )


# ---- sampling: the Python and Rust rules agree ------------------------------------------------------------
@pytest.mark.parametrize("seed", range(5))
def test_python_and_native_sampling_agree(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 12))
    times = np.concatenate([[0.0], np.cumsum(rng.uniform(0.003, 0.2, n - 1))])
    q = np.cumsum(rng.uniform(-0.01, 0.01, (n, 6)), axis=0)
    lim = limits(1.0)
    py, rs = sample_trajectory(times, q, PERIOD, lim), native_sample(times, q, lim)
    assert py.shape == rs.shape == (int(np.ceil(times[-1] / PERIOD - 1e-9)), 6)
    np.testing.assert_allclose(rs, py, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(rs[-1], q[-1])


@pytest.mark.parametrize(
    ("times", "q", "match"),
    [
        ([0.0, 1.0], np.zeros((3, 6)), "2"),
        ([0.1, 1.0], np.zeros((2, 6)), r"times\[0\]"),
        ([0.0, 0.0], np.zeros((2, 6)), "strictly increasing"),
        ([0.0, np.nan], np.zeros((2, 6)), "strictly increasing"),
        ([0.0, 1.0], np.array([np.zeros(6), [0, 0, np.nan, 0, 0, 0]]), "not finite"),
        ([0.0, 1.0], np.array([np.zeros(6), [0, 0, 7.0, 0, 0, 0]]), "outside"),
        ([0.0, 0.002], np.array([np.zeros(6), np.full(6, 0.1)]), "over its limit"),
    ],
)
def test_both_samplers_refuse_the_same_paths(times: list[float], q: NDArray[np.float64], match: str) -> None:
    t = np.asarray(times, dtype=np.float64)
    with pytest.raises(ValueError, match=match):
        sample_trajectory(t, q, PERIOD, limits())
    with pytest.raises(ValueError, match=match):
        native_sample(t, q.astype(np.float64), limits())


# ---- through the emulator ---------------------------------------------------------------------------------
@pytest.fixture
def emu() -> Iterator[UREmulator]:
    cfg = EmulatorConfig(ports=EmulatorPorts.free(), version="5.9", plant="kinematic")
    with UREmulator(cfg) as e:
        yield e


def config(emu: UREmulator, stream: str, **kw: object) -> UR3Config:
    """500 periods (1 s) before a state is stale and a 200 ms read timeout: the shared test machine stalls
    processes at times. The storm check is off (the in-process emulator sends bursts on a loaded machine)."""
    base: dict[str, object] = {"gripper": False, "stale_periods": 500, "read_timeout_ms": 200}
    if stream == "native":
        base["servo_storm_late"] = 0
    return emu.client_config(servo_stream=stream, **{**base, **kw})


@pytest.fixture(params=["python", "native"])
def robot(emu: UREmulator, request: pytest.FixtureRequest) -> Iterator[UR3]:
    with UR3(config(emu, request.param)) as r:
        yield r


def line(q0: NDArray[np.float64], dq: NDArray[np.float64], seconds: float) -> tuple[NDArray, NDArray]:
    times = np.linspace(0.0, seconds, 11)
    return times, q0 + np.outer(times / seconds, dq)


def test_a_straight_line_reaches_its_target(emu: UREmulator, robot: UR3) -> None:
    q0 = robot.read_state().q.copy()
    dq = np.array([0.15, -0.1, 0.1, 0.05, 0.15, -0.15])
    times, path = line(q0, dq, 0.6)
    n = robot.servo_trajectory(times, path)
    assert n == 300
    assert wait_for(lambda: robot.trajectory_progress == (n, n), 10.0), robot.trajectory_progress
    q1 = path[-1]
    assert wait_for(lambda: bool(np.max(np.abs(emu.joint_positions() - q1)) < 1e-5), 3.0)
    assert wait_for(lambda: bool(np.max(np.abs(robot.read_state().q - q1)) < 1e-5), 1.0)
    sent = robot.sent_target
    assert sent is not None
    np.testing.assert_allclose(sent, q1, atol=1e-12)
    stats = emu.stats()
    assert stats.protective_stops == 0
    assert stats.max_implied_speed_ratio < 1.0
    log = robot.servo_log.arrays()
    assert np.isfinite(log["send"]).sum() >= n


def test_invalid_trajectories_are_refused_and_nothing_is_sent(emu: UREmulator, robot: UR3) -> None:
    q0 = robot.read_state().q.copy()
    time.sleep(0.05)
    calls = emu.stats().servoj_calls
    far = q0 + np.array([0.3, 0, 0, 0, 0, 0])
    nan = q0.copy()
    nan[4] = np.nan
    for times, path, match in [
        (np.array([0.0, 1.0]), np.stack([q0, nan]), "not finite"),
        (np.array([0.0, 1.0]), np.stack([q0, q0])[:, :5], "shape"),
        (np.array([0.0, 1.0]), np.stack([q0, q0 + np.array([0, 0, 9.0, 0, 0, 0])]), "outside"),
        (np.array([0.0, 0.01]), np.stack([q0, far]), "over its limit"),
        (np.array([0.0, 5.0]), np.stack([far, far]), "trajectory start"),
        (np.array([0.5, 1.0]), np.stack([q0, q0]), r"times\[0\]"),
    ]:
        with pytest.raises(RobotCommandError, match=match):
            robot.servo_trajectory(times, path)
    time.sleep(0.1)
    assert emu.stats().servoj_calls == calls  # the program only got keepalives
    assert robot.trajectory_progress is None


def test_a_connection_drop_mid_motion_stops_all_sending(emu: UREmulator, robot: UR3) -> None:
    q0 = robot.read_state().q.copy()
    times, path = line(q0, np.array([0.3, 0, 0, 0, 0.3, 0]), 2.0)
    robot.servo_trajectory(times, path)
    assert wait_for(lambda: (robot.trajectory_progress or (0, 0))[0] > 50)
    emu.drop_connections()
    assert wait_for(lambda: not robot.is_connected, 2.0)
    with pytest.raises(DeviceNotConnectedError, match="link lost: realtime connection closed"):
        robot.servo_trajectory(times, path)
    log_n = int(np.isfinite(robot.servo_log.arrays()["send"]).sum())
    time.sleep(0.2)
    assert int(np.isfinite(robot.servo_log.arrays()["send"]).sum()) == log_n  # nothing further
    assert wait_for(lambda: emu.controller.running_program is None, 2.0)
    robot.disconnect()
    robot.connect()  # a fresh stream on the new connection
    q = robot.read_state().q.copy()
    times, path = line(q, np.full(6, 0.02), 0.2)
    n = robot.servo_trajectory(times, path)
    assert wait_for(lambda: robot.trajectory_progress == (n, n), 5.0)


def test_the_program_ending_is_reported_and_commands_refused(emu: UREmulator, robot: UR3) -> None:
    q0 = robot.read_state().q.copy()
    emu.controller.stop_program("test: operator pressed stop")
    assert wait_for(lambda: not robot.program_active, 2.0)
    with pytest.raises(RobotFaultError, match="control program not running"):
        robot.servo_trajectory(np.array([0.0]), q0[None])
    robot.start_program()
    robot.servo_trajectory(np.array([0.0, 0.1]), np.stack([q0, q0 + 0.01]))


# ---- native only ------------------------------------------------------------------------------------------
@pytest.fixture
def emulator_process() -> Iterator[dict[str, int]]:
    """The emulator in its own process (``metadp-deploy emulate``): its frames keep coming whatever this
    process's GIL does. Yields its ports."""
    cmd = [sys.executable, "-m", "metadp_deploy.cli", "-q", "emulate", "ur3", "--json", "--ports", "free"]
    cmd += ["--plant", "kinematic", "--version", "5.9"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline() if proc.stdout is not None else ""
        if not line:
            raise RuntimeError("the emulator process did not start")
        yield json.loads(line)
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def test_the_native_stream_keeps_sending_while_python_holds_the_gil(emulator_process: dict[str, int]) -> None:
    """A regular expression that backtracks for a few hundred ms holds the GIL the whole time (the re
    engine never releases it). The native thread goes on sending one setpoint per frame; a Python stream
    could not send at all in that window."""
    p = emulator_process
    cfg = UR3Config(
        realtime_port=p["realtime"],
        primary_port=p["primary"],
        secondary_port=p["secondary"],
        dashboard_port=p["dashboard"],
        gripper=False,
        stale_periods=500,
        read_timeout_ms=200,
        servo_stream="native",
        servo_storm_late=0,
    )
    with UR3(cfg) as robot:
        q0 = robot.read_state().q.copy()
        times, path = line(q0, np.full(6, 0.2), 2.0)
        robot.servo_trajectory(times, path)
        time.sleep(0.1)
        # each extra "a" doubles the backtracking; grow the text until one call holds the GIL long enough
        # to tell (how long a length takes depends on the machine: 21 took 76 ms on one, 300 ms on another)
        pattern = re.compile(r"(a+)+$")
        for n in range(16, 30):
            t0 = time.monotonic()
            assert pattern.match("a" * n + "b") is None  # holds the GIL throughout
            t1 = time.monotonic()
            if t1 - t0 > 0.15:
                break
        assert t1 - t0 > 0.15, "the GIL-holding call was too short to tell"
        log = robot.servo_log.arrays()
        inside = int(np.sum((log["send"] > t0 + 0.01) & (log["send"] < t1 - 0.01)))
        periods = (t1 - t0 - 0.02) / PERIOD
        # generous: the machine is shared and loaded; without the GIL the thread still gets most periods
        assert inside > 0.3 * periods, f"{inside} sends in {periods:.0f} periods"


def test_native_stream_refuses_what_it_cannot_do(emu: UREmulator) -> None:
    with pytest.raises(ValueError, match="servo_stream"):
        emu.client_config(servo_stream="rust")
    with pytest.raises(ValueError, match="check_speed"):
        emu.client_config(servo_stream="native", check_speed=False)
    with pytest.raises(ValueError, match="storm"):
        emu.client_config(servo_stream="native", servo_storm_late=10, servo_storm_window=5)
    with UR3(config(emu, "native")) as robot:
        assert isinstance(robot.servo_stream, NativeServoStream)
        with pytest.raises(RobotCommandError, match="servo callback"):
            robot.set_servo_callback(lambda _s: None)
        robot.set_servo_callback(None)


def test_a_native_servoj_jump_is_never_sent(emu: UREmulator) -> None:
    """A servoj target one period away at 25x the joint speed limit, stored in the stream directly (past
    the robot's own check): the Rust thread refuses to send it, holds, reports the fault, and refuses
    commands until the program is restarted."""
    with UR3(config(emu, "native")) as robot:
        stream = robot.servo_stream
        assert isinstance(stream, NativeServoStream)
        q0 = robot.read_state().q.copy()
        robot.servo_joints(q0 + 0.001)
        assert wait_for(lambda: robot.sent_target is not None)
        calls = emu.stats().servoj_calls
        jump = q0 + np.array([0.0, 0.0, 0.0, 0.0, 0.0, UR3_VELOCITY_LIMITS[5] * PERIOD * 25])
        stream.servoj(jump, time.monotonic(), "test")
        assert wait_for(lambda: stream.fault is not None, 2.0)
        assert "over its limit" in str(stream.fault)
        time.sleep(0.1)
        assert emu.stats().servoj_calls <= calls + 2  # at most the pending small steps, never the jump
        assert emu.stats().protective_stops == 0
        sent = robot.sent_target
        assert sent is not None and float(np.max(np.abs(sent - q0))) < 0.01
        with pytest.raises(RobotFaultError, match="holds after a fault"):
            robot.servo_joints(q0)
        robot.start_program()  # an explicit restart clears the hold
        robot.servo_joints(robot.read_state().q)


def test_a_native_storm_holds_the_motion(emu: UREmulator) -> None:
    """Frames that arrive in batches (the host could not keep up) make a storm: the stream holds."""
    with UR3(config(emu, "native", servo_storm_late=3, servo_storm_window=10)) as robot:
        q0 = robot.read_state().q.copy()
        times, path = line(q0, np.full(6, 0.2), 3.0)
        robot.servo_trajectory(times, path)
        stream = robot.servo_stream
        assert isinstance(stream, NativeServoStream)
        # From now on the realtime server sends every second frame together with the one before it (two
        # frames in one send, on the real socket): the stream sees a batch, a late cycle, every 2 periods.
        listeners = emu.controller.frame_listeners
        at = listeners.index(emu.send_realtime_frame)
        send = listeners[at]
        held: list[bytes] = []

        def in_pairs(frame: bytes) -> None:
            held.append(frame)
            if len(held) == 2:
                send(b"".join(held))
                held.clear()

        listeners[at] = in_pairs
        try:
            assert wait_for(lambda: stream.fault is not None, 5.0), stream.stats
        finally:
            listeners[at] = send
        assert "storm" in str(stream.fault)
        assert robot.trajectory_progress is None
        assert stream.stats["late_cycles"] >= 3
