"""The realtime interface (port 30003): framing, field layouts by frame length, and the parsed state.

A frame is a big-endian ``int32`` total length (including itself) followed by IEEE-754 big-endian doubles.
Field ``i`` sits at byte ``4 + 8 * i``. The layouts grew by appending fields, so the parser reads every
frame by prefix: the length word says which optional tails are present.

=========  =======  ==================================================================
length     version  tail present (double index)
=========  =======  ==================================================================
1044       3.0–3.1  fields 0–129 (time … V_actual)
1060       3.2–3.4  + digital_outputs (130), program_state (131)
1108       3.5–3.9, + elbow_position (132–134), elbow_velocity (135–137)
           5.0–5.3
1116       3.10+,   + safety_status (138)
           5.4–5.8
1140       5.9      + 3 UR-internal doubles (ignored)
1220       5.10+    + 13 doubles: payload mass/CoG/inertia and 3 UR-internal values in an order
                    the public sources disagree on (ignored, kept raw in ``RealtimeState.tail``)
=========  =======  ==================================================================

Documented choices where the sources are uncertain:

- ``digital_input_bits`` / ``digital_outputs``: read as a double and converted to ``int`` (the UR note says
  "bits encoded as int64_t", one old driver reads the raw 8 bytes). The emulator sends 0, which both readings
  agree on; a raw-int reading is also offered by :func:`raw_uint64`.
- ``program_state``: the RTDE ``runtime_state`` numbering (:class:`~.constants.ProgramState`).
- Frames longer than 1116 bytes: everything after ``safety_status`` is ignored, which is correct under both
  readings of the 5.9/5.10 tails.
"""

from __future__ import annotations

import dataclasses
import math
import struct

import numpy as np
from numpy.typing import NDArray

from metadp_deploy.robots.ur.constants import ProgramState

#: Frame length (bytes) → first software version that sends it.
FRAME_LENGTHS: dict[int, str] = {
    1044: "3.0",
    1060: "3.2",
    1108: "3.5",
    1116: "3.10",
    1140: "5.9",
    1220: "5.10",
}
MIN_FRAME_LENGTH = 1044
#: Largest frame any known version sends; anything longer is treated as corrupt.
MAX_FRAME_LENGTH = 1220


def expected_frame_length(version: tuple[int, int]) -> int:
    """Frame length that software ``(major, minor)`` sends.

    Raises:
        ValueError: for versions before 3.0 (pre-CB3 layouts are not supported).
    """
    major, minor = version
    if major < 3:
        raise ValueError(f"realtime layouts before 3.0 are not supported, got version {major}.{minor}")
    if major == 3:
        if minor <= 1:
            return 1044
        if minor <= 4:
            return 1060
        if minor <= 9:
            return 1108
        return 1116
    if major == 5 and minor <= 3:
        return 1108
    if major == 5 and minor <= 8:
        return 1116
    if major == 5 and minor == 9:
        return 1140
    return 1220


class FrameError(ValueError):
    """A realtime frame is malformed (wrong length, truncated, implausible values)."""


# (name, first double index, count); counts of 1 are scalars.
_FIELDS: tuple[tuple[str, int, int], ...] = (
    ("time", 0, 1),
    ("q_target", 1, 6),
    ("qd_target", 7, 6),
    ("qdd_target", 13, 6),
    ("i_target", 19, 6),
    ("m_target", 25, 6),
    ("q_actual", 31, 6),
    ("qd_actual", 37, 6),
    ("i_actual", 43, 6),
    ("i_control", 49, 6),
    ("tool_vector_actual", 55, 6),
    ("tcp_speed_actual", 61, 6),
    ("tcp_force", 67, 6),
    ("tool_vector_target", 73, 6),
    ("tcp_speed_target", 79, 6),
    ("digital_input_bits", 85, 1),
    ("motor_temperatures", 86, 6),
    ("controller_timer", 92, 1),
    ("test_value", 93, 1),
    ("robot_mode", 94, 1),
    ("joint_modes", 95, 6),
    ("safety_mode", 101, 1),
    ("tool_accelerometer", 108, 3),
    ("speed_scaling", 117, 1),
    ("linear_momentum_norm", 118, 1),
    ("v_main", 121, 1),
    ("v_robot", 122, 1),
    ("i_robot", 123, 1),
    ("v_actual", 124, 6),
)
# Optional tails: (name, first index, count); present when the frame reaches their end.
_OPTIONAL: tuple[tuple[str, int, int], ...] = (
    ("digital_outputs", 130, 1),
    ("program_state", 131, 1),
    ("elbow_position", 132, 3),
    ("elbow_velocity", 135, 3),
    ("safety_status", 138, 1),
)
_SAFETY_STATUS_END = 139


def field_offset(name: str) -> int:
    """Byte offset of field ``name`` in a frame (counting the 4-byte length word)."""
    for fname, idx, _ in (*_FIELDS, *_OPTIONAL):
        if fname == name:
            return 4 + 8 * idx
    raise KeyError(f"unknown realtime field {name!r}")


@dataclasses.dataclass(frozen=True)
class RealtimeState:
    """One parsed realtime frame. Arrays are ``(6,)`` float64 unless noted; UR units (rad, m, s).

    Attributes:
        length: the frame's length word, bytes.
        time: controller time since start, s.
        q_target, qd_target, qdd_target: commanded joint position/velocity/acceleration.
        q_actual, qd_actual: measured joint positions (rad) and velocities (rad/s).
        i_actual: joint currents, A.
        tool_vector_actual: TCP pose ``[x, y, z, rx, ry, rz]`` (m, rotation vector rad) in the base frame.
        tcp_speed_actual: TCP twist ``[vx, vy, vz, wx, wy, wz]``.
        tcp_force: generalised TCP force.
        tool_vector_target: commanded TCP pose.
        digital_input_bits: input bits (see the module note on their encoding).
        motor_temperatures: °C.
        controller_timer: controller real-time thread execution time.
        test_value: UR-internal (the project's emulator puts its send time there).
        robot_mode: :class:`~.constants.RobotMode` value.
        joint_modes: per-joint mode codes.
        safety_mode: :class:`~.constants.SafetyMode` value.
        speed_scaling: speed slider × target speed fraction, in [0, 1].
        digital_outputs: output bits, or ``None`` before 3.2.
        program_state: :class:`~.constants.ProgramState` value, or ``None`` before 3.2.
        elbow_position: ``(3,)`` m, or ``None`` before 3.5.
        safety_status: or ``None`` before 3.10/5.4.
        tail: the doubles after ``safety_status`` (5.9+), uninterpreted.
    """

    length: int
    time: float
    q_target: NDArray[np.float64]
    qd_target: NDArray[np.float64]
    qdd_target: NDArray[np.float64]
    q_actual: NDArray[np.float64]
    qd_actual: NDArray[np.float64]
    i_actual: NDArray[np.float64]
    tool_vector_actual: NDArray[np.float64]
    tcp_speed_actual: NDArray[np.float64]
    tcp_force: NDArray[np.float64]
    tool_vector_target: NDArray[np.float64]
    digital_input_bits: int
    motor_temperatures: NDArray[np.float64]
    controller_timer: float
    test_value: float
    robot_mode: int
    joint_modes: NDArray[np.float64]
    safety_mode: int
    speed_scaling: float
    digital_outputs: int | None
    program_state: int | None
    elbow_position: NDArray[np.float64] | None
    safety_status: int | None
    tail: tuple[float, ...]

    @property
    def program_running(self) -> bool:
        """A program is running (``False`` if the frame has no program_state, i.e. before 3.2)."""
        return self.program_state == ProgramState.PLAYING


def raw_uint64(frame: bytes, offset: int) -> int:
    """The 8 bytes at ``offset`` as a big-endian unsigned integer (the other reading of bit fields)."""
    return int.from_bytes(frame[offset : offset + 8], "big")


def _as_int(value: float, name: str) -> int:
    if not math.isfinite(value) or abs(value) > 2**53:
        raise FrameError(f"realtime frame field {name}: expected an integer-valued double, got {value!r}")
    return round(value)


def parse_realtime_frame(frame: bytes | bytearray | memoryview) -> RealtimeState:
    """Parse one complete frame (length word included).

    Raises:
        FrameError: the length word disagrees with the buffer, the frame is shorter than the 3.0 layout
            or longer than any known one, or a mode/time field is implausible (garbage or a misaligned frame).
    """
    buf = bytes(frame)
    if len(buf) < 4:
        raise FrameError(f"realtime frame: need at least 4 bytes for the length word, got {len(buf)}")
    (length,) = struct.unpack_from(">i", buf, 0)
    if length != len(buf):
        raise FrameError(
            f"realtime frame: length word says {length} bytes, got {len(buf)} (truncated frame?)"
        )
    if length < MIN_FRAME_LENGTH or length > MAX_FRAME_LENGTH or (length - 4) % 8:
        raise FrameError(
            f"realtime frame: length {length} is not a supported layout "
            f"(expected {MIN_FRAME_LENGTH}..{MAX_FRAME_LENGTH} bytes, 4 + 8·n; "
            f"known: {sorted(FRAME_LENGTHS)})"
        )
    d = np.frombuffer(buf, dtype=">f8", offset=4).astype(np.float64)
    n = d.shape[0]

    def vec(idx: int, count: int) -> NDArray[np.float64]:
        return d[idx : idx + count].copy()

    time_ = float(d[0])
    if not math.isfinite(time_) or time_ < 0:
        raise FrameError(f"realtime frame: controller time must be finite and >= 0, got {time_!r}")
    robot_mode = _as_int(float(d[94]), "robot_mode")
    if not -1 <= robot_mode <= 8:
        raise FrameError(f"realtime frame: robot_mode must be in [-1, 8], got {robot_mode}")
    safety_mode = _as_int(float(d[101]), "safety_mode")
    if not 0 <= safety_mode <= 15:
        raise FrameError(f"realtime frame: safety_mode must be in [0, 15], got {safety_mode}")
    q_actual = vec(31, 6)
    if not np.all(np.isfinite(q_actual)):
        raise FrameError(f"realtime frame: q_actual is not finite: {q_actual.tolist()}")

    def opt_int(idx: int, name: str) -> int | None:
        return _as_int(float(d[idx]), name) if n > idx else None

    program_state = opt_int(131, "program_state")
    if program_state is not None and not 0 <= program_state <= 5:
        raise FrameError(f"realtime frame: program_state must be in [0, 5], got {program_state}")

    return RealtimeState(
        length=length,
        time=time_,
        q_target=vec(1, 6),
        qd_target=vec(7, 6),
        qdd_target=vec(13, 6),
        q_actual=q_actual,
        qd_actual=vec(37, 6),
        i_actual=vec(43, 6),
        tool_vector_actual=vec(55, 6),
        tcp_speed_actual=vec(61, 6),
        tcp_force=vec(67, 6),
        tool_vector_target=vec(73, 6),
        digital_input_bits=_as_int(float(d[85]), "digital_input_bits"),
        motor_temperatures=vec(86, 6),
        controller_timer=float(d[92]),
        test_value=float(d[93]),
        robot_mode=robot_mode,
        joint_modes=vec(95, 6),
        safety_mode=safety_mode,
        speed_scaling=float(d[117]),
        digital_outputs=opt_int(130, "digital_outputs"),
        program_state=program_state,
        elbow_position=vec(132, 3) if n >= 135 else None,
        safety_status=opt_int(138, "safety_status"),
        tail=tuple(float(v) for v in d[_SAFETY_STATUS_END:]) if n > _SAFETY_STATUS_END else (),
    )


class FrameSplitter:
    """Reassembles frames from a byte stream, independent of how ``recv()`` cut it.

    Several frames may arrive in one read and one frame may span reads. Bytes that do not start with a
    plausible length word (garbage, or the rest of a corrupt frame) are skipped up to the next plausible
    length word; a frame that fails :func:`parse_realtime_frame` is dropped one byte at a time, so the next
    good frame inside it is found again.

    Args:
        accepted_lengths: frame lengths to accept (default: every known layout).
    """

    def __init__(self, accepted_lengths: frozenset[int] | None = None) -> None:
        self._accepted = accepted_lengths or frozenset(FRAME_LENGTHS)
        self._patterns = [struct.pack(">i", n) for n in sorted(self._accepted)]
        self._buf = bytearray()
        #: Bytes skipped while resynchronising.
        self.skipped_bytes = 0
        #: Frames dropped because they did not parse.
        self.bad_frames = 0

    @property
    def pending(self) -> int:
        """Bytes buffered but not yet part of a complete frame."""
        return len(self._buf)

    def _resync(self) -> bool:
        """Drop bytes up to the next plausible length word; False if none is in the buffer."""
        best = -1
        for pat in self._patterns:
            i = self._buf.find(pat, 1)
            if i >= 0 and (best < 0 or i < best):
                best = i
        if best < 0:
            keep = 3  # a length word may be split across reads
            drop = max(0, len(self._buf) - keep)
            self.skipped_bytes += drop
            del self._buf[:drop]
            return False
        self.skipped_bytes += best
        del self._buf[:best]
        return True

    def _chain_ok(self, start: int) -> bool:
        """A frame starts at ``start`` and the bytes after it (if any arrived) start another frame."""
        if len(self._buf) < start + 4:
            return True
        length = int.from_bytes(self._buf[start : start + 4], "big", signed=True)
        if length not in self._accepted:
            return False
        nxt = start + length
        if len(self._buf) < nxt + 4:
            return True
        return int.from_bytes(self._buf[nxt : nxt + 4], "big", signed=True) in self._accepted

    def _truncated_restart(self, length: int) -> int:
        """If the candidate frame at 0 is followed by bytes that are not a frame, and a consistent frame
        chain starts inside it, return that start offset (the candidate was truncated); else 0."""
        if len(self._buf) < length + 4 or self._chain_ok(0):
            return 0
        for pat in self._patterns:
            i = self._buf.find(pat, 4, length)
            while 0 <= i < length:
                if self._chain_ok(i):
                    return i
                i = self._buf.find(pat, i + 1, length)
        return 0

    def feed(self, data: bytes | bytearray | memoryview) -> list[RealtimeState]:
        """Add received bytes; return the states of every frame completed by them, in order."""
        self._buf += data
        out: list[RealtimeState] = []
        while len(self._buf) >= 4:
            length = int.from_bytes(self._buf[:4], "big", signed=True)
            if length not in self._accepted:
                if not self._resync():
                    break
                continue
            if len(self._buf) < length:
                break
            restart = self._truncated_restart(length)
            if restart > 0:
                # The length word promised more bytes than the frame had: a later frame starts inside it.
                self.bad_frames += 1
                self.skipped_bytes += restart
                del self._buf[:restart]
                continue
            frame = bytes(self._buf[:length])
            try:
                out.append(parse_realtime_frame(frame))
            except FrameError:
                self.bad_frames += 1
                self.skipped_bytes += 1
                del self._buf[:1]
                continue
            del self._buf[:length]
        return out
