"""The emulator driven by the real third-party client, ur_rtde (PyPI ``ur-rtde``, in the dev extra).

Each emulator runs as ``metadp-deploy emulate ur3`` in its own process on its own loopback address (see
conftest.py): ur_rtde holds the GIL while it waits, and it only knows the standard ports.
"""

from __future__ import annotations

import json
import math
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

rtde_receive = pytest.importorskip("rtde_receive", reason="needs the ur-rtde wheel (pip install ur-rtde)")
import dashboard_client  # noqa: E402  (same wheel as rtde_receive)
import rtde_control  # noqa: E402
import rtde_io  # noqa: E402

from metadp_deploy.robots.ur.realtime import FrameSplitter, RealtimeState  # noqa: E402


def wait_for(cond: Any, timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.005)
    return bool(cond())


class RealtimeReader:
    """The project's realtime parser on 30003, keeping every frame (controller time → frame)."""

    def __init__(self, host: str, port: int) -> None:
        self.sock = socket.create_connection((host, port), timeout=3)
        self.frames: dict[float, RealtimeState] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        sp = FrameSplitter()
        while not self._stop.is_set():
            try:
                data = self.sock.recv(65536)
            except OSError:
                return
            if not data:
                return
            for f in sp.feed(data):
                self.frames[round(f.time, 9)] = f

    def close(self) -> None:
        self._stop.set()
        self.sock.close()
        self._thread.join(timeout=2)


def test_receive_reads_agree_with_the_emulator_and_the_realtime_stream(ur3_kinematic: Any) -> None:
    emu = ur3_kinematic
    rt = RealtimeReader(emu.host, emu.ports["realtime"])
    recv = rtde_receive.RTDEReceiveInterface(emu.host)
    ctrl = rtde_control.RTDEControlInterface(emu.host)
    try:
        q0 = recv.getActualQ()
        target = list(q0)
        target[0] += 0.4
        assert ctrl.moveJ(target, 0.8, 1.0, True)  # asynchronous: the arm moves while we sample
        samples = []
        t_end = time.monotonic() + 0.6
        while time.monotonic() < t_end:
            t1 = recv.getTimestamp()
            q = recv.getActualQ()
            pose = recv.getActualTCPPose()
            if recv.getTimestamp() == t1:  # all three from one data package
                samples.append((t1, q, pose))
            time.sleep(0.01)
        time.sleep(0.1)
        matched = 0
        for t, q, pose in samples:
            frame = rt.frames.get(round(t, 9))
            if frame is None:
                continue
            matched += 1
            # the same controller cycle on both interfaces: the same numbers, bit for bit
            np.testing.assert_array_equal(q, frame.q_actual)
            np.testing.assert_allclose(pose, frame.tool_vector_actual, atol=1e-12)
        assert matched >= 0.8 * len(samples) and matched >= 10
        moving = {round(float(s[1][0]), 6) for s in samples}
        assert len(moving) > 5  # the samples saw the arm move
        assert wait_for(lambda: ctrl.getAsyncOperationProgress() < 0, 5)
        assert wait_for(ctrl.isSteady, 2)
        state = emu.state()
        np.testing.assert_allclose(recv.getActualQ(), state["q_actual"], atol=1e-12)
        np.testing.assert_allclose(recv.getActualTCPPose(), state["tcp_pose"], atol=1e-12)
        assert recv.getRobotMode() == 7 and recv.getSafetyMode() == 1 and recv.getRuntimeState() == 2
        assert recv.getRobotStatus() == 0b11  # powered on, program running
        assert recv.getSafetyStatusBits() == 1  # normal
        assert recv.getSpeedScaling() == 1.0 and recv.getTargetSpeedFraction() == 1.0
    finally:
        ctrl.stopScript()
        ctrl.disconnect()
        recv.disconnect()
        rt.close()


def test_movel_moves_the_twin_tcp_on_a_straight_line(ur3_twin: Any) -> None:
    emu = ur3_twin
    recv = rtde_receive.RTDEReceiveInterface(emu.host)
    ctrl = rtde_control.RTDEControlInterface(emu.host)
    try:
        start = np.array(recv.getActualTCPPose())
        goal = start.copy()
        goal[:3] += (0.06, -0.04, -0.05)
        assert ctrl.moveL(list(goal), 0.1, 0.5, True)
        path = []
        while ctrl.getAsyncOperationProgress() >= 0 or not path:
            path.append(recv.getActualTCPPose())
            time.sleep(0.004)
        assert wait_for(ctrl.isSteady, 3)
        end = np.array(recv.getActualTCPPose())
        assert np.linalg.norm(end[:3] - goal[:3]) < 1e-3  # within 1 mm at the end
        pts = np.array(path)[:, :3]
        d = (goal[:3] - start[:3]) / np.linalg.norm(goal[:3] - start[:3])
        rel = pts - start[:3]
        off_line = np.linalg.norm(rel - np.outer(rel @ d, d), axis=1)
        assert len(pts) > 50 and off_line.max() < 3e-3  # the twin follows the line within 3 mm meanwhile
        # the orientation was kept (rotation vectors may flip sign near pi, compare as matrices)
        assert np.allclose(np.abs(end[3:]), np.abs(start[3:]), atol=5e-3)
    finally:
        ctrl.stopScript()
        ctrl.disconnect()
        recv.disconnect()


def _stream_servoj(emu: Any, period: float, seconds: float) -> tuple[np.ndarray, np.ndarray]:
    """Stream a 0.3 rad/s ramp-and-sine on joint 0 through ``servoJ`` at ``period``; (commanded, measured)."""
    recv = rtde_receive.RTDEReceiveInterface(emu.host)
    ctrl = rtde_control.RTDEControlInterface(emu.host)
    try:
        q0 = np.array(recv.getActualQ())
        sent, seen = [], []
        n = round(seconds / period)
        for i in range(n):
            t_start = ctrl.initPeriod()
            q = q0.copy()
            q[0] += 0.1 * math.sin(2 * math.pi * 0.5 * i * period)
            q[1] += 0.05 * (1 - math.cos(2 * math.pi * 0.5 * i * period))
            assert ctrl.servoJ(list(q), 0.5, 0.5, period, 0.1, 300)
            sent.append(q)
            seen.append(recv.getActualQ())
            ctrl.waitPeriod(t_start)
        # hold the last setpoint: the servo settles on it (within 0.5 s on an idle host; up to 2 s allowed,
        # as the Python emulator runs fewer cycles a second on a loaded one)
        for _ in range(round(2.0 / period)):
            t_start = ctrl.initPeriod()
            assert ctrl.servoJ(list(sent[-1]), 0.5, 0.5, period, 0.1, 300)
            ctrl.waitPeriod(t_start)
            if np.max(np.abs(np.array(recv.getActualQ()) - sent[-1])) < 1e-3:
                break
        assert np.max(np.abs(np.array(recv.getActualQ()) - sent[-1])) < 1e-3
        assert ctrl.servoStop(4.0)
        assert wait_for(ctrl.isSteady, 3)
        assert ctrl.isProgramRunning()
        return np.array(sent), np.array(seen)
    finally:
        time.sleep(0.2)  # let the emulator's log reach us: printed (and shown) when the test fails
        print("".join(emu.stderr[-30:]))
        ctrl.stopScript()
        ctrl.disconnect()
        recv.disconnect()


def _tracking_error(sent: np.ndarray, seen: np.ndarray, window: int) -> float:
    """Largest distance of a measured joint vector from the setpoints sent just before it."""
    errs = []
    for k in range(window, len(seen)):
        errs.append(np.min(np.max(np.abs(sent[k - window : k + 1] - seen[k]), axis=1)))
    return float(np.max(errs))


def test_servoj_streaming_at_125_hz_tracks(ur3_kinematic: Any) -> None:
    sent, seen = _stream_servoj(ur3_kinematic, 0.008, 2.0)
    # the servo lags a few periods (lookahead 0.1 s, gain 300: the UR defaults); on a quiet host 10
    # setpoints (80 ms) hold every measured point, the window allows for the shared test machine
    assert _tracking_error(sent, seen, 25) < 4e-3


@pytest.mark.slow
def test_servoj_streaming_at_500_hz_tracks(ur3_eseries: Any) -> None:
    sent, seen = _stream_servoj(ur3_eseries, 0.002, 2.0)
    # the program thread of the emulator interprets ur_rtde's script in Python: at 500 Hz on the shared
    # 2-core host it sometimes misses setpoints, so the window and bound are wider than at 125 Hz
    # (8.9-9.6 mrad measured on an idle 2.0 GHz Xeon host, where one emulator cycle takes ~3 ms of Python)
    assert _tracking_error(sent, seen, 100) < 12e-3


def test_control_interface_calls(ur3_kinematic: Any) -> None:
    emu = ur3_kinematic
    recv = rtde_receive.RTDEReceiveInterface(emu.host)
    ctrl = rtde_control.RTDEControlInterface(emu.host)
    try:
        q = recv.getActualQ()
        pose = recv.getActualTCPPose()
        ik = ctrl.getInverseKinematics(pose)
        np.testing.assert_allclose(ik, q, atol=1e-6)
        assert ctrl.isSteady()
        assert ctrl.getForwardKinematics(q, ctrl.getTCPOffset()) == pytest.approx(pose, abs=1e-9)
        # speedJ / speedL, each ended by speedStop
        assert ctrl.speedJ([0.2, 0, 0, 0, 0, 0], 1.0, 0.008)
        assert wait_for(lambda: abs(recv.getActualQd()[0] - 0.2) < 1e-6, 2)
        assert ctrl.speedStop(2.0)
        assert wait_for(ctrl.isSteady, 2)
        assert ctrl.speedL([0, 0, 0.02, 0, 0, 0], 0.25, 0.008)
        assert wait_for(lambda: abs(recv.getActualTCPSpeed()[2] - 0.02) < 1e-3, 2)
        assert ctrl.speedStop(1.0)
        assert wait_for(ctrl.isSteady, 2)
        # stopJ / stopL interrupt an asynchronous moveJ / moveL
        q_far = list(recv.getActualQ())
        q_far[0] -= 0.5
        assert ctrl.moveJ(q_far, 0.5, 1.0, True)
        time.sleep(0.3)
        ctrl.stopJ(2.0)
        assert wait_for(ctrl.isSteady, 2)
        assert abs(recv.getActualQ()[0] - q_far[0]) > 0.1  # stopped on the way
        far = list(recv.getActualTCPPose())
        far[2] -= 0.05
        assert ctrl.moveL(far, 0.05, 0.5, True)
        time.sleep(0.3)
        ctrl.stopL(0.5)
        assert wait_for(ctrl.isSteady, 2)
        assert abs(recv.getActualTCPPose()[2] - far[2]) > 0.01
        # setTcp: the reported TCP moves by the offset, along the tool z axis
        before = np.array(recv.getActualTCPPose())
        offset = np.array(ctrl.getTCPOffset())
        assert ctrl.setTcp([offset[0], offset[1], offset[2] + 0.05, 0, 0, 0])
        assert wait_for(lambda: np.linalg.norm(np.array(recv.getActualTCPPose())[:3] - before[:3]) > 0.049, 2)
        assert np.linalg.norm(np.array(recv.getActualTCPPose())[:3] - before[:3]) == pytest.approx(
            0.05, abs=1e-6
        )
        assert ctrl.getTCPOffset()[2] == pytest.approx(offset[2] + 0.05, abs=1e-9)
        assert ctrl.setTcp(list(offset))
        # setPayload is stored and reported back over RTDE
        assert ctrl.setPayload(1.25, [0.0, 0.01, 0.04])
        assert wait_for(lambda: recv.getPayload() == 1.25, 2)
        assert recv.getPayloadCog() == pytest.approx([0.0, 0.01, 0.04])
        assert ctrl.setGravity([0.0, 0.0, 9.82])
        # the RTDE watchdog: kicked it holds, left alone it stops the program (then re-upload the script)
        assert ctrl.setWatchdog(5.0)
        for _ in range(10):
            assert ctrl.kickWatchdog()
            time.sleep(0.05)
        assert ctrl.isProgramRunning()
        assert wait_for(lambda: not ctrl.isProgramRunning(), 2)
        assert ctrl.reuploadScript()
        assert wait_for(ctrl.isProgramRunning, 5)
        # forceMode cannot be honoured by the twin: the program stops with a runtime error, as a controller's
        ctrl.forceMode([0] * 6, [0, 0, 1, 0, 0, 0], [0, 0, 5, 0, 0, 0], 2, [0.1] * 6)
        assert wait_for(lambda: not ctrl.isProgramRunning(), 2)
        assert not ctrl.moveJ(q, 0.5, 0.5)  # and later calls report failure instead of moving
    finally:
        time.sleep(0.2)  # let the emulator's log reach us: printed (and shown) when the test fails
        print("".join(emu.stderr[-30:]))
        ctrl.disconnect()
        recv.disconnect()


def test_io_interface_outputs_and_speed_slider(ur3_kinematic: Any) -> None:
    emu = ur3_kinematic
    recv = rtde_receive.RTDEReceiveInterface(emu.host)
    io = rtde_io.RTDEIOInterface(emu.host)
    ctrl = rtde_control.RTDEControlInterface(emu.host)
    try:
        assert io.setStandardDigitalOut(3, True)
        assert io.setConfigurableDigitalOut(1, True)
        assert wait_for(lambda: recv.getDigitalOutState(3), 2)
        assert wait_for(lambda: recv.getDigitalOutState(9), 2)  # configurable outputs are bits 8-15
        assert not recv.getDigitalOutState(2)
        assert emu.state()["digital_output_bits"] == (1 << 3) | (1 << 9)
        assert io.setStandardDigitalOut(3, False)
        assert wait_for(lambda: not recv.getDigitalOutState(3), 2)

        def move_time(fraction: float, sign: float) -> float:
            assert io.setSpeedSlider(fraction)
            assert wait_for(lambda: recv.getTargetSpeedFraction() == fraction, 2)
            q = recv.getActualQ()
            q[0] += sign * 0.3
            t0 = recv.getTimestamp()
            assert ctrl.moveJ(q, 0.6, 1.2)
            return recv.getTimestamp() - t0

        full = move_time(1.0, 1)
        half = move_time(0.5, -1)
        assert half == pytest.approx(2 * full, rel=0.15)  # the slider slows the plant's motion down
        assert io.setSpeedSlider(1.0)
    finally:
        ctrl.stopScript()
        ctrl.disconnect()
        io.disconnect()
        recv.disconnect()


def test_every_dashboard_client_method(ur3_eseries: Any, ur3_kinematic: Any) -> None:
    emu = ur3_eseries
    d = dashboard_client.DashboardClient(emu.host)
    d.connect()
    assert d.isConnected()
    assert d.polyscopeVersion() == "5.9.0.0"
    assert d.getSerialNumber().isdigit()
    assert d.isInRemoteControl()
    assert d.getRobotModel() == "UR3"
    assert d.robotmode() == "Robotmode: RUNNING"
    assert d.safetymode() == "Safetymode: NORMAL"
    assert d.safetystatus() == "Safetystatus: NORMAL"
    assert d.programState().startswith("STOPPED")
    assert not d.running()
    assert d.getLoadedProgram() == "No program loaded"
    assert not d.isProgramSaved()
    with pytest.raises(RuntimeError, match="File not found"):
        d.loadURP("/programs/missing.urp")
    with pytest.raises(RuntimeError, match="Failed to execute: play"):
        d.play()
    with pytest.raises(RuntimeError, match="Failed to execute: pause"):
        d.pause()
    with pytest.raises(RuntimeError, match="Failed to execute: stop"):
        d.stop()  # nothing runs
    d.popup("hello from the test")
    d.closePopup()
    d.closeSafetyPopup()
    d.addToLog("a log line")
    # setUserRole takes a ur_rtde::UserRole that the Python wheel does not export: send its request directly
    assert emu.dashboard("setUserRole operator") == "Setting user role: operator"
    assert emu.dashboard("getUserRole") == "OPERATOR"
    d.powerOff()
    assert d.robotmode() == "Robotmode: POWER_OFF"
    d.powerOn()
    assert d.robotmode() == "Robotmode: IDLE"
    d.brakeRelease()
    assert d.robotmode() == "Robotmode: RUNNING"
    emu.dashboard("emulator reset stats")
    d.unlockProtectiveStop()  # nothing to unlock: the controller answers the same
    d.restartSafety()
    assert d.robotmode() == "Robotmode: POWER_OFF"  # restart safety leaves the arm powered off
    d.powerOn()
    d.brakeRelease()
    assert d.robotmode() == "Robotmode: RUNNING"
    d.quit()
    d.disconnect()
    # a CB3 controller has no serial-number or remote-control command; ur_rtde refuses them itself
    cb3 = dashboard_client.DashboardClient(ur3_kinematic.host)
    cb3.connect()
    assert cb3.polyscopeVersion() == "3.14.0.0"
    with pytest.raises(RuntimeError, match="not supported"):
        cb3.getSerialNumber()
    assert not cb3.isInRemoteControl()
    cb3.disconnect()


def test_bad_rtde_input_is_rejected_while_others_are_served(ur3_kinematic: Any) -> None:
    emu = ur3_kinematic
    recv = rtde_receive.RTDEReceiveInterface(emu.host)
    try:
        with pytest.raises(RuntimeError, match=r"not found by the controller: \[bogus_variable\]"):
            rtde_receive.RTDEReceiveInterface(emu.host, -1.0, ["timestamp", "bogus_variable"])
        raw = socket.create_connection((emu.host, emu.ports["rtde"]), timeout=3)
        raw.sendall(struct.pack(">HBH", 5, ord("V"), 2))
        assert raw.recv(4) == b"\x00\x04V\x01"
        names = b"actual_q"  # an output, not an input: a wrong recipe type
        raw.sendall(struct.pack(">HB", 3 + len(names), ord("I")) + names)
        assert raw.recv(64) == b"\x00\x0dI\x00NOT_FOUND"
        stalled = socket.create_connection((emu.host, emu.ports["rtde"]), timeout=3)
        stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        setup = struct.pack(">d", 125.0) + ",".join(["actual_q"] * 60).encode()
        stalled.sendall(struct.pack(">HBH", 5, ord("V"), 2))
        stalled.sendall(
            struct.pack(">HB", 3 + len(setup), ord("O")) + setup + struct.pack(">HB", 3, ord("S"))
        )
        garbage = socket.create_connection((emu.host, emu.ports["rtde"]), timeout=3)
        garbage.sendall(b"\x00\x00\x00\xde\xad\xbe\xef")
        t0 = recv.getTimestamp()
        time.sleep(1.5)
        assert recv.getTimestamp() - t0 > 1.0  # the good client kept receiving
        assert recv.isConnected()
        received = b""
        while chunk := garbage.recv(4096):  # an exception message, then the server closes that connection
            received += chunk
        assert b"invalid package size 0" in received
        for s in (raw, stalled, garbage):
            s.close()
        stats = emu.dashboard("emulator stats")
        assert '"overruns"' in stats
    finally:
        recv.disconnect()


def test_the_ur_rtde_demo_script_runs_against_emulate_ur3(emulate_ur3: Any) -> None:
    """benches/ur_rtde_demo.py, unchanged, against ``metadp-deploy emulate ur3 --power-off`` (the twin)."""
    script = Path(__file__).resolve().parents[2] / "benches" / "ur_rtde_demo.py"
    with emulate_ur3("--power-off") as emu:
        out = subprocess.run(
            [sys.executable, str(script), emu.host, "--seconds", "2"],
            capture_output=True,
            text=True,
            timeout=120,
        )
    assert out.returncode == 0, out.stderr[-3000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["servoj_steps"] == 250 and result["safety_mode"] == 1
    assert result["movel_error_m"] < 1e-3
    assert result["tcp_error_m"] < 2e-3


def test_jog_and_freedrive(emulate_ur3: Any) -> None:
    """jogStart/jogStop, and freedriveMode, which ur_rtde's script only contains from PolyScope 5.10."""
    with emulate_ur3("--plant", "kinematic", "--version", "5.10") as emu:
        recv = rtde_receive.RTDEReceiveInterface(emu.host)
        ctrl = rtde_control.RTDEControlInterface(emu.host)
        try:
            z0 = recv.getActualTCPPose()[2]
            assert ctrl.jogStart([0, 0, 0.02, 0, 0, 0])
            time.sleep(0.5)
            assert ctrl.jogStop()
            assert wait_for(ctrl.isSteady, 2)
            # ~0.5 s at 2 cm/s with the ramps: up to 10 mm; an e-Series emulator that cannot keep its 500 Hz
            # on a slow host (4.4 mm measured on an idle 2.0 GHz Xeon) runs fewer cycles in the 0.5 s
            assert 0.002 < recv.getActualTCPPose()[2] - z0 < 0.012
            assert ctrl.getFreedriveStatus() == 0
            assert ctrl.freedriveMode()
            assert ctrl.getFreedriveStatus() == 1
            assert ctrl.endFreedriveMode()
            assert ctrl.getFreedriveStatus() == 0
            assert ctrl.isProgramRunning()
        finally:
            ctrl.stopScript()
            ctrl.disconnect()
            recv.disconnect()
