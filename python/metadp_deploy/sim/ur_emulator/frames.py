"""Byte builders for what a UR controller sends: realtime frames and primary/secondary messages.

The layouts are the ones the client parses (see :mod:`metadp_deploy.robots.ur.realtime` and
:mod:`metadp_deploy.robots.ur.primary`); the client's tests build their frames independently of this module.
"""

from __future__ import annotations

import dataclasses
import struct
import time

import numpy as np
from numpy.typing import NDArray

from metadp_deploy.motion.ik import DHParameters
from metadp_deploy.robots.ur.realtime import expected_frame_length, field_offset

__all__ = [
    "RealtimeSample",
    "build_realtime_frame",
    "build_robot_state_message",
    "build_text_message",
    "build_version_message",
    "stamp_send_time",
]

_TEST_VALUE = field_offset("test_value")


@dataclasses.dataclass
class RealtimeSample:
    """What one realtime frame reports. Arrays are ``(6,)``; UR units; poses ``[x, y, z, rx, ry, rz]``."""

    time: float
    q_target: NDArray[np.float64]
    qd_target: NDArray[np.float64]
    qdd_target: NDArray[np.float64]
    q_actual: NDArray[np.float64]
    qd_actual: NDArray[np.float64]
    tool_vector_actual: NDArray[np.float64]
    tcp_speed_actual: NDArray[np.float64]
    tool_vector_target: NDArray[np.float64]
    robot_mode: int
    safety_mode: int
    program_state: int
    speed_scaling: float = 1.0
    joint_mode: int = 253
    send_time: float = 0.0
    elbow_position: NDArray[np.float64] | None = None


def build_realtime_frame(s: RealtimeSample, version: tuple[int, int]) -> bytes:
    """One frame of exactly the length that ``version`` sends (see the realtime module's table)."""
    length = expected_frame_length(version)
    n = (length - 4) // 8
    d = np.zeros(max(n, 139), dtype=np.float64)
    d[0] = s.time
    d[1:7] = s.q_target
    d[7:13] = s.qd_target
    d[13:19] = s.qdd_target
    d[31:37] = s.q_actual
    d[37:43] = s.qd_actual
    d[55:61] = s.tool_vector_actual
    d[61:67] = s.tcp_speed_actual
    d[73:79] = s.tool_vector_target
    d[79:85] = s.tcp_speed_actual
    d[85] = 0.0  # digital inputs: 0 reads the same as a double or as raw int64 bits
    d[86:92] = 35.0  # motor temperatures, °C
    d[92] = 0.0005  # controller_timer
    d[93] = s.send_time  # test_value (UR-internal): CLOCK_MONOTONIC; restamped at the send (stamp_send_time)
    d[94] = s.robot_mode
    d[95:101] = s.joint_mode
    d[101] = s.safety_mode
    d[108:111] = (0.0, 0.0, 9.81)
    d[117] = s.speed_scaling
    d[121:123] = 48.0
    d[123] = 1.0
    d[124:130] = 48.0
    d[130] = 0.0
    d[131] = s.program_state
    if s.elbow_position is not None:
        d[132:135] = s.elbow_position
    d[138] = s.safety_mode
    return struct.pack(">i", length) + d[:n].astype(">f8").tobytes()


def stamp_send_time(frame: bytes) -> bytes:
    """``frame`` with its ``test_value`` set to ``time.monotonic()`` now, right before it is sent.

    The realtime server stamps each frame this way, so a client's lateness (its setpoint's send time minus
    this stamp) starts at the send and not at the control cycle that built the frame. A frame too short to
    carry ``test_value`` (an empty frame of a failed cycle) is returned as it is.
    """
    if len(frame) < _TEST_VALUE + 8:
        return frame
    return frame[:_TEST_VALUE] + struct.pack(">d", time.monotonic()) + frame[_TEST_VALUE + 8 :]


def _message(kind: int, body: bytes) -> bytes:
    return struct.pack(">iB", 5 + len(body), kind) + body


def _subpackage(sub: int, data: bytes) -> bytes:
    return struct.pack(">IB", 5 + len(data), sub) + data


def build_version_message(
    version: tuple[int, int], bugfix: int = 0, build: int = 0, timestamp: int = 0
) -> bytes:
    """Robot message (type 20) of kind VERSION (3): ``URControl major.minor.bugfix.build``."""
    name = b"URControl"
    body = struct.pack(">QbB", timestamp, -1, 3) + struct.pack(">b", len(name)) + name
    body += struct.pack(">BBii", version[0], version[1], bugfix, build) + b"01-01-2026, 00:00:00"
    return _message(20, body)


def build_text_message(text: str, timestamp: int = 0, source: int = -2) -> bytes:
    """Robot message (type 20) of kind TEXT (0), e.g. the output of ``textmsg``."""
    return _message(20, struct.pack(">QbB", timestamp, source, 0) + text.encode("utf-8"))


def build_robot_state_message(
    *,
    version: tuple[int, int],
    timestamp_us: int,
    power_on: bool,
    protective_stopped: bool,
    emergency_stopped: bool,
    program_running: bool,
    robot_mode: int,
    speed_scaling: float,
    q_actual: NDArray[np.float64],
    q_target: NDArray[np.float64],
    qd_actual: NDArray[np.float64],
    tcp_pose: NDArray[np.float64],
    tcp_offset: NDArray[np.float64],
    dh: DHParameters,
) -> bytes:
    """Robot state (type 16) with sub-packages robot mode (0), joint data (1), cartesian (4), kinematics (5).

    The robot-mode sub-package is 46 bytes (3.2+) or 47 bytes (5.x); cartesian info carries the TCP offset;
    kinematics info carries the arm's DH table ``dh`` (theta, a, d, alpha, as URCL reads them).
    """
    mode = struct.pack(
        ">Q7?bBdd",
        timestamp_us,
        True,
        True,
        power_on,
        emergency_stopped,
        protective_stopped,
        program_running,
        False,
        robot_mode,
        0,
        speed_scaling,
        speed_scaling,
    ) + struct.pack(">d", 1.0)
    if version[0] >= 5:
        mode += b"\x00"
    joints = b"".join(
        struct.pack(">dddffffB", q_actual[j], q_target[j], qd_actual[j], 0.1, 48.0, 35.0, 0.0, 253)
        for j in range(6)
    )
    cart = struct.pack(">6d", *tcp_pose) + struct.pack(">6d", *tcp_offset)
    kin = (
        struct.pack(">6I", *([0] * 6))
        + struct.pack(">24d", *dh.theta, *dh.a, *dh.d, *dh.alpha)
        + struct.pack(">I", 2)
    )
    body = (
        _subpackage(0, mode)
        + _subpackage(1, joints)
        + _subpackage(4, cart)
        + _subpackage(5, kin)
        + _subpackage(
            3, b"\x00" * 68
        )  # masterboard data: sent, but not parsed by the client (skipped by size)
    )
    return _message(16, body)
