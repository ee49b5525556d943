"""Byte-level tests of the realtime (30003) parser.

Frames are built here from the documented byte offsets (offset = 4 + 8 · double index, big-endian), not with
the emulator's builder, so the parser is checked against the documentation rather than against itself.
"""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from metadp_deploy.robots.ur.constants import ProgramState, RobotMode, SafetyMode
from metadp_deploy.robots.ur.realtime import (
    FrameError,
    FrameSplitter,
    expected_frame_length,
    field_offset,
    parse_realtime_frame,
    raw_uint64,
)

# Documented byte offsets (UR realtime guide / the project's UR reference table).
OFF_TIME = 4
OFF_Q_TARGET = 12
OFF_Q_ACTUAL = 252
OFF_QD_ACTUAL = 300
OFF_TOOL_VECTOR = 444
OFF_TCP_SPEED = 492
OFF_DIGITAL_IN = 684
OFF_ROBOT_MODE = 756
OFF_SAFETY_MODE = 812
OFF_SPEED_SCALING = 940
OFF_DIGITAL_OUT = 1044
OFF_PROGRAM_STATE = 1052
OFF_ELBOW = 1060
OFF_SAFETY_STATUS = 1108
ALL_LENGTHS = (1044, 1060, 1108, 1116, 1140, 1220)


def build_frame(
    length: int, *, t: float = 12.5, seed: int = 0, robot_mode: int = 7, safety: int = 1
) -> bytes:
    """A frame of ``length`` bytes with recognisable values at the documented offsets."""
    rng = np.random.default_rng(seed)
    buf = bytearray(struct.pack(">i", length) + bytes(length - 4))

    def put(off: int, *vals: float) -> None:
        struct.pack_into(f">{len(vals)}d", buf, off, *vals)

    put(OFF_TIME, t)
    put(OFF_Q_TARGET, *rng.uniform(-3, 3, 6))
    put(OFF_Q_ACTUAL, *(0.1 * (i + 1) + seed for i in range(6)))
    put(OFF_QD_ACTUAL, *(-0.01 * (i + 1) for i in range(6)))
    put(OFF_TOOL_VECTOR, 0.3, -0.2, 0.25, 0.0, math.pi, 0.0)
    put(OFF_TCP_SPEED, 0.01, 0.02, 0.03, 0.0, 0.0, 0.1)
    put(OFF_DIGITAL_IN, 5.0)
    put(OFF_ROBOT_MODE, float(robot_mode))
    put(OFF_SAFETY_MODE, float(safety))
    put(OFF_SPEED_SCALING, 0.75)
    if length >= 1060:
        put(OFF_DIGITAL_OUT, 3.0)
        put(OFF_PROGRAM_STATE, float(ProgramState.PLAYING))
    if length >= 1108:
        put(OFF_ELBOW, 0.1, 0.2, 0.3)
    if length >= 1116:
        put(OFF_SAFETY_STATUS, float(safety))
    if length > 1116:
        put(1116, *([9.5] * ((length - 1116) // 8)))
    return bytes(buf)


def test_documented_offsets_match_the_parser_table() -> None:
    assert field_offset("q_actual") == OFF_Q_ACTUAL
    assert field_offset("tool_vector_actual") == OFF_TOOL_VECTOR
    assert field_offset("robot_mode") == OFF_ROBOT_MODE
    assert field_offset("safety_mode") == OFF_SAFETY_MODE
    assert field_offset("speed_scaling") == OFF_SPEED_SCALING
    assert field_offset("program_state") == OFF_PROGRAM_STATE
    assert field_offset("safety_status") == OFF_SAFETY_STATUS
    with pytest.raises(KeyError, match="nope"):
        field_offset("nope")


@pytest.mark.parametrize("length", ALL_LENGTHS)
def test_parse_every_supported_length(length: int) -> None:
    st_ = parse_realtime_frame(build_frame(length, seed=1))
    assert st_.length == length
    assert st_.time == 12.5
    np.testing.assert_allclose(st_.q_actual, [1.1, 1.2, 1.3, 1.4, 1.5, 1.6])
    np.testing.assert_allclose(st_.qd_actual, [-0.01, -0.02, -0.03, -0.04, -0.05, -0.06])
    np.testing.assert_allclose(st_.tool_vector_actual, [0.3, -0.2, 0.25, 0.0, math.pi, 0.0])
    assert st_.robot_mode == RobotMode.RUNNING
    assert st_.safety_mode == SafetyMode.NORMAL
    assert st_.speed_scaling == 0.75
    assert st_.digital_input_bits == 5
    if length == 1044:
        assert st_.program_state is None and st_.digital_outputs is None
        assert not st_.program_running
    else:
        assert st_.program_state == ProgramState.PLAYING and st_.program_running
        assert st_.digital_outputs == 3
    assert (st_.elbow_position is None) == (length < 1108)
    assert (st_.safety_status is None) == (length < 1116)
    assert len(st_.tail) == (length - 1116) // 8 if length > 1116 else st_.tail == ()


@pytest.mark.parametrize(
    ("version", "length"),
    [((3, 0), 1044), ((3, 1), 1044), ((3, 2), 1060), ((3, 4), 1060), ((3, 5), 1108), ((3, 9), 1108),
     ((3, 10), 1116), ((3, 14), 1116), ((5, 3), 1108), ((5, 4), 1116), ((5, 8), 1116), ((5, 9), 1140),
     ((5, 10), 1220), ((5, 15), 1220)],
)  # fmt: skip
def test_expected_length_by_version(version: tuple[int, int], length: int) -> None:
    assert expected_frame_length(version) == length


def test_pre_cb3_versions_are_refused() -> None:
    with pytest.raises(ValueError, match=r"before 3\.0"):
        expected_frame_length((1, 8))


def test_digital_bits_have_both_readings() -> None:
    frame = build_frame(1116)
    assert parse_realtime_frame(frame).digital_input_bits == 5
    assert raw_uint64(frame, OFF_DIGITAL_IN) == struct.unpack(">Q", struct.pack(">d", 5.0))[0]


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda f: f[:-8], "length word says"),
        (lambda f: struct.pack(">i", 1000) + f[4:1000], "not a supported layout"),
        (lambda f: f[:2], "at least 4 bytes"),
        (lambda f: f[:4] + struct.pack(">d", float("nan")) + f[12:], "controller time"),
        (lambda f: f[:OFF_ROBOT_MODE] + struct.pack(">d", 42.0) + f[OFF_ROBOT_MODE + 8 :], "robot_mode"),
        (lambda f: f[:OFF_SAFETY_MODE] + struct.pack(">d", -3.0) + f[OFF_SAFETY_MODE + 8 :], "safety_mode"),
        (
            lambda f: f[:OFF_PROGRAM_STATE] + struct.pack(">d", 9.0) + f[OFF_PROGRAM_STATE + 8 :],
            "program_state",
        ),
    ],
)
def test_malformed_frames_raise_clear_errors(mutate: object, message: str) -> None:
    frame = build_frame(1116)
    with pytest.raises(FrameError, match=message):
        parse_realtime_frame(mutate(frame))  # type: ignore[operator]


def test_merged_reads_give_every_frame_in_order() -> None:
    frames = [build_frame(1116, t=float(i), seed=i) for i in range(5)]
    sp = FrameSplitter()
    states = sp.feed(b"".join(frames))
    assert [s.time for s in states] == [0.0, 1.0, 2.0, 3.0, 4.0]
    assert sp.pending == 0 and sp.skipped_bytes == 0


@given(cuts=st.lists(st.integers(min_value=1, max_value=400), min_size=1, max_size=40))
def test_split_reads_at_any_boundary(cuts: list[int]) -> None:
    stream = b"".join(build_frame(length, t=float(i)) for i, length in enumerate((1116, 1116, 1140, 1044)))
    sp = FrameSplitter()
    out = []
    pos = 0
    for c in cuts:
        out += sp.feed(stream[pos : pos + c])
        pos += c
    out += sp.feed(stream[pos:])
    assert [s.time for s in out] == [0.0, 1.0, 2.0, 3.0]
    assert [s.length for s in out] == [1116, 1116, 1140, 1044]


def test_one_byte_at_a_time() -> None:
    stream = build_frame(1108, t=1.0) + build_frame(1108, t=2.0)
    sp = FrameSplitter()
    out = []
    for i in range(len(stream)):
        out += sp.feed(stream[i : i + 1])
    assert [s.time for s in out] == [1.0, 2.0]


@given(garbage=st.binary(min_size=1, max_size=300))
def test_garbage_prefix_is_skipped(garbage: bytes) -> None:
    good = [build_frame(1116, t=float(i + 1)) for i in range(3)]
    sp = FrameSplitter(frozenset({1116}))
    out = sp.feed(garbage + b"".join(good))
    # The garbage can at worst hide behind a plausible length word; the frames after it always come through.
    assert [s.time for s in out][-2:] == [2.0, 3.0]
    assert out[-3].time == 1.0 or sp.bad_frames > 0


def test_garbage_prefix_exact_skip_count() -> None:
    garbage = b"\x00\x01\x02hello realtime\xff" * 3
    sp = FrameSplitter()
    out = sp.feed(garbage + build_frame(1116, t=7.0))
    assert [s.time for s in out] == [7.0]
    assert sp.skipped_bytes == len(garbage)


def test_truncated_frame_is_dropped_and_the_next_one_recovered() -> None:
    a = build_frame(1116, t=1.0)[:900]  # the connection lost the end of this frame
    b = build_frame(1116, t=2.0)
    c = build_frame(1116, t=3.0)
    sp = FrameSplitter()
    out = sp.feed(a) + sp.feed(b) + sp.feed(c)
    assert [s.time for s in out] == [2.0, 3.0]
    assert sp.bad_frames >= 1


def test_truncated_final_frame_waits_for_the_rest() -> None:
    frame = build_frame(1140, t=4.0)
    sp = FrameSplitter()
    assert sp.feed(frame[:700]) == []
    assert sp.pending == 700
    assert [s.time for s in sp.feed(frame[700:])] == [4.0]


def test_protective_stop_mode_is_reported() -> None:
    st_ = parse_realtime_frame(build_frame(1116, safety=int(SafetyMode.PROTECTIVE_STOP)))
    assert st_.safety_mode == SafetyMode.PROTECTIVE_STOP
