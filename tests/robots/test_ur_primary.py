"""Byte-level tests of the primary/secondary (30001/30002) parser; messages built from the documented
layouts.
"""

from __future__ import annotations

import struct

import numpy as np
import pytest

from metadp_deploy.robots.ur.primary import (
    MessageSplitter,
    PrimaryProtocolError,
    PrimaryState,
    TextMessage,
    VersionMessage,
    parse_message,
)


def message(kind: int, body: bytes) -> bytes:
    return struct.pack(">iB", 5 + len(body), kind) + body


def sub(sub_type: int, data: bytes) -> bytes:
    return struct.pack(">IB", 5 + len(data), sub_type) + data


def version_message(major: int, minor: int, bugfix: int = 3, build: int = 1234) -> bytes:
    name = b"URControl"
    body = struct.pack(">QbB", 99, -1, 3) + bytes([len(name)]) + name
    body += struct.pack(">BBii", major, minor, bugfix, build) + b"22-05-2023, 10:00:00"
    return message(20, body)


def robot_mode(size: int) -> bytes:
    data = struct.pack(">Q7?bBdd", 123456, True, True, True, False, True, True, False, 7, 0, 1.0, 0.5)
    if size >= 46:
        data += struct.pack(">d", 1.0)
    if size == 47:
        data += b"\x00"
    return sub(0, data)


def joint_data() -> bytes:
    return sub(
        1,
        b"".join(
            struct.pack(">dddffffB", 0.1 * j, 0.2 * j, -0.01 * j, 1.0, 48.0, 30.0, 0.0, 253) for j in range(6)
        ),
    )


def test_version_message() -> None:
    msg = parse_message(version_message(3, 14, 5, 1000))
    assert isinstance(msg, VersionMessage)
    assert msg.project_name == "URControl"
    assert (msg.major, msg.minor, msg.bugfix, msg.build) == (3, 14, 5, 1000)
    assert msg.version == (3, 14)
    assert msg.build_date.startswith("22-05-2023")


@pytest.mark.parametrize("mode_size", [38, 46, 47])
def test_robot_state_with_unknown_subpackages_skipped_by_size(mode_size: int) -> None:
    cart = sub(
        4, struct.pack(">6d", 0.3, -0.2, 0.1, 0.0, 3.14, 0.0) + struct.pack(">6d", 0, 0, 0.15, 0, 0, 0)
    )
    unknown = sub(42, b"\xab" * 37)
    masterboard = sub(3, b"\x00" * 68)
    msg = parse_message(message(16, robot_mode(mode_size) + unknown + joint_data() + masterboard + cart))
    assert isinstance(msg, PrimaryState)
    assert msg.robot_mode is not None
    assert len(robot_mode(mode_size)) == mode_size
    assert msg.robot_mode.robot_mode == 7 and msg.robot_mode.protective_stopped
    assert msg.robot_mode.speed_scaling == 0.5
    assert (msg.robot_mode.target_speed_fraction_limit is None) == (mode_size == 38)
    assert msg.joints is not None
    np.testing.assert_allclose(msg.joints.q_actual, [0.1 * j for j in range(6)])
    assert msg.joints.joint_mode == (253,) * 6
    assert msg.cartesian is not None and msg.cartesian.tcp_offset is not None
    np.testing.assert_allclose(msg.cartesian.tcp_pose[:3], [0.3, -0.2, 0.1])
    assert msg.skipped_subpackages == (42, 3)
    assert msg.kinematics is None


def test_text_message_and_unknown_types() -> None:
    text = parse_message(message(20, struct.pack(">QbB", 1, -2, 0) + b"hello from the robot"))
    assert isinstance(text, TextMessage) and text.text == "hello from the robot"
    assert parse_message(message(5, b"\x00" * 10)) is None  # MODBUS_INFO: skipped
    assert parse_message(message(20, struct.pack(">QbB", 1, -2, 1) + b"\x00" * 8)) is None  # program label


def test_subpackage_overrunning_the_message_is_an_error() -> None:
    bad = struct.pack(">IB", 500, 1) + b"\x00" * 20
    with pytest.raises(PrimaryProtocolError, match="sub-package 1"):
        parse_message(message(16, bad))


def test_splitter_handles_split_and_merged_reads() -> None:
    stream = version_message(5, 9) + message(16, robot_mode(47) + joint_data()) + version_message(3, 2)
    sp = MessageSplitter()
    msgs = []
    for i in range(0, len(stream), 7):
        msgs += sp.feed(stream[i : i + 7])
    parsed = [parse_message(m) for m in msgs]
    assert isinstance(parsed[0], VersionMessage) and parsed[0].version == (5, 9)
    assert isinstance(parsed[1], PrimaryState)
    assert isinstance(parsed[2], VersionMessage) and parsed[2].version == (3, 2)


def test_splitter_rejects_impossible_sizes() -> None:
    with pytest.raises(PrimaryProtocolError, match="impossible message size"):
        MessageSplitter().feed(struct.pack(">iB", 2, 16))


def kinematics_info(theta: list[float], a: list[float], d: list[float], alpha: list[float]) -> bytes:
    """Sub-package 5 as URCL's ``kinematics_info.cpp`` reads it: checksums, theta, a, d, alpha, status."""
    return sub(
        5, struct.pack(">6I", *range(6)) + struct.pack(">24d", *theta, *a, *d, *alpha) + struct.pack(">I", 1)
    )


def test_kinematics_info_is_the_calibrated_dh_table() -> None:
    from metadp_deploy.motion.ik import UR3_DH

    cal = UR3_DH.perturbed(d=0.001, a=-0.002, alpha=0.003, theta=[0.001, -0.002, 0.0, 0.0, 0.004, 0.0])
    body = robot_mode(46) + kinematics_info(list(cal.theta), list(cal.a), list(cal.d), list(cal.alpha))
    msg = parse_message(message(16, body))
    assert isinstance(msg, PrimaryState) and msg.kinematics is not None
    assert msg.kinematics.calibration_status == 1 and msg.kinematics.checksum == (0, 1, 2, 3, 4, 5)
    assert msg.kinematics.dh_parameters() == cal


def test_a_non_finite_kinematics_table_is_refused() -> None:
    nan = [float("nan")] + [0.0] * 5
    msg = parse_message(message(16, kinematics_info(nan, [0.0] * 6, [0.1] * 6, [0.0] * 6)))
    assert isinstance(msg, PrimaryState) and msg.kinematics is not None
    with pytest.raises(PrimaryProtocolError, match="kinematics info: DH theta"):
        msg.kinematics.dh_parameters()
