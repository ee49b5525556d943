"""The primary/secondary interfaces (ports 30001/30002): message framing and the parts we read.

Every message is a big-endian ``int32`` size (including the 5-byte header) and a ``uint8`` type. Robot-state
messages (type 16) hold sub-packages, each ``uint32`` size (including itself) + ``uint8`` sub-type + data;
robot messages (type 20) carry a timestamp, a source and a message type (version, text, errors, ...).
Unknown message types and unknown sub-packages are skipped by their size, and not every state message
contains every sub-package, so every field of :class:`PrimaryState` is optional.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import logging
import os
import socket
import struct
import threading
import time
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from metadp_deploy.motion.ik import DHParameters
from metadp_deploy.robots.ur.constants import SECONDARY_PORT

logger = logging.getLogger(__name__)

# Message types (URCL primary/package_header.h).
MSG_ROBOT_STATE = 16
MSG_ROBOT_MESSAGE = 20
MSG_DISCONNECT = -1
# Robot-state sub-package types.
SUB_ROBOT_MODE = 0
SUB_JOINT_DATA = 1
SUB_TOOL_DATA = 2
SUB_MASTERBOARD = 3
SUB_CARTESIAN = 4
SUB_KINEMATICS = 5
# Robot-message types.
RMSG_TEXT = 0
RMSG_PROGRAM_LABEL = 1
RMSG_POPUP = 2
RMSG_VERSION = 3
RMSG_SAFETY_MODE = 5
RMSG_ERROR_CODE = 6
RMSG_RUNTIME_EXCEPTION = 10

#: Upper bound on a message size; anything larger means the stream is corrupt.
MAX_MESSAGE_SIZE = 1 << 20


class PrimaryProtocolError(ValueError):
    """The primary/secondary byte stream is malformed."""


@dataclasses.dataclass(frozen=True)
class VersionMessage:
    """The controller's software version (the first message after connecting).

    Attributes:
        project_name: normally ``"URControl"``.
        major, minor, bugfix, build: the version numbers.
        build_date: free text.
    """

    project_name: str
    major: int
    minor: int
    bugfix: int
    build: int
    build_date: str

    @property
    def version(self) -> tuple[int, int]:
        """``(major, minor)``."""
        return (self.major, self.minor)


@dataclasses.dataclass(frozen=True)
class TextMessage:
    """A robot message carrying text (``textmsg``, runtime exceptions, popups, errors).

    Attributes:
        timestamp: controller timestamp (as sent).
        source: message source code.
        kind: robot-message type (0 text, 2 popup, 6 error code, 10 runtime exception, ...).
        text: the message text.
    """

    timestamp: int
    source: int
    kind: int
    text: str


@dataclasses.dataclass(frozen=True)
class RobotModeData:
    """Sub-package 0. Sizes: 38 bytes (3.0–3.1), 46 (3.2+), 47 (5.x)."""

    timestamp: int
    real_robot_connected: bool
    robot_enabled: bool
    power_on: bool
    emergency_stopped: bool
    protective_stopped: bool
    program_running: bool
    program_paused: bool
    robot_mode: int
    control_mode: int
    target_speed_fraction: float
    speed_scaling: float
    target_speed_fraction_limit: float | None


@dataclasses.dataclass(frozen=True)
class JointData:
    """Sub-package 1: ``(6,)`` arrays of actual/target positions (rad), velocities, currents, modes."""

    q_actual: NDArray[np.float64]
    q_target: NDArray[np.float64]
    qd_actual: NDArray[np.float64]
    current: NDArray[np.float64]
    voltage: NDArray[np.float64]
    motor_temperature: NDArray[np.float64]
    joint_mode: tuple[int, ...]


@dataclasses.dataclass(frozen=True)
class CartesianInfo:
    """Sub-package 4: TCP pose ``(6,)`` [x, y, z, rx, ry, rz] and (3.2+) the TCP offset ``(6,)``."""

    tcp_pose: NDArray[np.float64]
    tcp_offset: NDArray[np.float64] | None


@dataclasses.dataclass(frozen=True)
class KinematicsInfo:
    """Sub-package 5: the arm's (factory-calibrated) DH table, each ``(6,)``: joint offsets ``dh_theta``
    (rad), ``dh_a`` and ``dh_d`` (metres), ``dh_alpha`` (rad), as URCL's ``kinematics_info.cpp`` reads
    them."""

    checksum: tuple[int, ...]
    dh_theta: NDArray[np.float64]
    dh_a: NDArray[np.float64]
    dh_d: NDArray[np.float64]
    dh_alpha: NDArray[np.float64]
    calibration_status: int

    def dh_parameters(self) -> DHParameters:
        """The table as :class:`~metadp_deploy.motion.ik.DHParameters` (what the IK takes).

        Raises:
            PrimaryProtocolError: a value is NaN or infinite.
        """
        try:
            return DHParameters(
                d=tuple(self.dh_d), a=tuple(self.dh_a), alpha=tuple(self.dh_alpha), theta=tuple(self.dh_theta)
            )
        except ValueError as exc:
            raise PrimaryProtocolError(f"kinematics info: {exc}") from exc


@dataclasses.dataclass(frozen=True)
class PrimaryState:
    """One robot-state message (type 16); fields are ``None`` when the sub-package was absent.

    Attributes:
        skipped_subpackages: sub-types that were present but not parsed (skipped by size).
    """

    robot_mode: RobotModeData | None = None
    joints: JointData | None = None
    cartesian: CartesianInfo | None = None
    kinematics: KinematicsInfo | None = None
    skipped_subpackages: tuple[int, ...] = ()


PrimaryMessage = VersionMessage | TextMessage | PrimaryState


def _parse_robot_mode(data: bytes) -> RobotModeData:
    # data excludes the 5-byte sub-package header.
    if len(data) < 33:
        raise PrimaryProtocolError(f"robot mode sub-package: expected >= 38 bytes, got {len(data) + 5}")
    ts, connected, enabled, power, estop, pstop, running, paused = struct.unpack_from(">Q7?", data, 0)
    mode, control = struct.unpack_from(">bB", data, 15)
    tsf, scaling = struct.unpack_from(">dd", data, 17)
    limit = struct.unpack_from(">d", data, 33)[0] if len(data) >= 41 else None
    return RobotModeData(
        ts, connected, enabled, power, estop, pstop, running, paused, mode, control, tsf, scaling, limit
    )


def _parse_joints(data: bytes) -> JointData:
    if len(data) < 6 * 41:
        raise PrimaryProtocolError(f"joint data sub-package: expected 251 bytes, got {len(data) + 5}")
    rows = [struct.unpack_from(">dddffffB", data, 41 * j) for j in range(6)]
    col = np.array([r[:7] for r in rows], dtype=np.float64)
    return JointData(
        q_actual=col[:, 0].copy(),
        q_target=col[:, 1].copy(),
        qd_actual=col[:, 2].copy(),
        current=col[:, 3].copy(),
        voltage=col[:, 4].copy(),
        motor_temperature=col[:, 5].copy(),
        joint_mode=tuple(int(r[7]) for r in rows),
    )


def _parse_cartesian(data: bytes) -> CartesianInfo:
    if len(data) < 48:
        raise PrimaryProtocolError(f"cartesian info sub-package: expected >= 53 bytes, got {len(data) + 5}")
    pose = np.array(struct.unpack_from(">6d", data, 0))
    offset = np.array(struct.unpack_from(">6d", data, 48)) if len(data) >= 96 else None
    return CartesianInfo(pose, offset)


def _parse_kinematics(data: bytes) -> KinematicsInfo:
    if len(data) < 24 + 192 + 4:
        raise PrimaryProtocolError(f"kinematics info sub-package: expected 225 bytes, got {len(data) + 5}")
    checksum = struct.unpack_from(">6I", data, 0)
    dh = np.array(struct.unpack_from(">24d", data, 24)).reshape(4, 6)
    (status,) = struct.unpack_from(">I", data, 216)
    return KinematicsInfo(checksum, dh[0].copy(), dh[1].copy(), dh[2].copy(), dh[3].copy(), status)


def parse_robot_state(body: bytes) -> PrimaryState:
    """Parse the body (after the 5-byte message header) of a type-16 message."""
    fields: dict[str, object] = {}
    skipped: list[int] = []
    pos = 0
    while pos < len(body):
        if len(body) - pos < 5:
            raise PrimaryProtocolError(
                f"robot state: {len(body) - pos} stray bytes after the last sub-package"
            )
        size, sub = struct.unpack_from(">IB", body, pos)
        if size < 5 or pos + size > len(body):
            raise PrimaryProtocolError(
                f"robot state: sub-package {sub} at byte {pos} has size {size}, "
                f"but only {len(body) - pos} bytes remain"
            )
        data = body[pos + 5 : pos + size]
        if sub == SUB_ROBOT_MODE:
            fields["robot_mode"] = _parse_robot_mode(data)
        elif sub == SUB_JOINT_DATA:
            fields["joints"] = _parse_joints(data)
        elif sub == SUB_CARTESIAN:
            fields["cartesian"] = _parse_cartesian(data)
        elif sub == SUB_KINEMATICS:
            fields["kinematics"] = _parse_kinematics(data)
        else:
            skipped.append(sub)
        pos += size
    return PrimaryState(**fields, skipped_subpackages=tuple(skipped))  # type: ignore[arg-type]


def parse_robot_message(body: bytes) -> VersionMessage | TextMessage | None:
    """Parse the body of a type-20 message; ``None`` for robot-message types we do not read."""
    if len(body) < 10:
        raise PrimaryProtocolError(f"robot message: expected >= 15 bytes, got {len(body) + 5}")
    ts, source, kind = struct.unpack_from(">QbB", body, 0)
    rest = body[10:]
    if kind == RMSG_VERSION:
        if len(rest) < 1:
            raise PrimaryProtocolError("version message: missing project name length")
        n = struct.unpack_from(">b", rest, 0)[0]
        if n < 0 or len(rest) < 1 + n + 10:
            raise PrimaryProtocolError(
                f"version message: truncated ({len(rest) + 15} bytes, name length {n})"
            )
        name = rest[1 : 1 + n].decode("utf-8", "replace")
        major, minor, bugfix, build = struct.unpack_from(">BBii", rest, 1 + n)
        date = rest[1 + n + 10 :].decode("utf-8", "replace").rstrip("\x00")
        return VersionMessage(name, major, minor, bugfix, build, date)
    if kind == RMSG_TEXT:
        return TextMessage(ts, source, kind, rest.decode("utf-8", "replace"))
    if kind in (RMSG_ERROR_CODE, RMSG_RUNTIME_EXCEPTION, RMSG_POPUP):
        # These carry numeric fields before the text; keep the printable part as the text.
        text = rest.decode("utf-8", "replace")
        printable = "".join(c for c in text if c.isprintable())
        return TextMessage(ts, source, kind, printable)
    return None


def parse_message(msg: bytes) -> PrimaryMessage | None:
    """Parse one complete message (header included); ``None`` for types we skip."""
    if len(msg) < 5:
        raise PrimaryProtocolError(f"primary message: need 5 header bytes, got {len(msg)}")
    size, kind = struct.unpack_from(">ib", msg, 0)
    if size != len(msg):
        raise PrimaryProtocolError(f"primary message: size word says {size}, got {len(msg)} bytes")
    body = bytes(msg[5:])
    if kind == MSG_ROBOT_STATE:
        return parse_robot_state(body)
    if kind == MSG_ROBOT_MESSAGE:
        return parse_robot_message(body)
    return None


class MessageSplitter:
    """Splits the primary/secondary byte stream into complete messages by their size word."""

    def __init__(self) -> None:
        self._buf = bytearray()

    def feed(self, data: bytes | bytearray | memoryview) -> list[bytes]:
        """Add received bytes; return the complete messages (header included), in order.

        Raises:
            PrimaryProtocolError: a size word is impossible (the stream is corrupt; reconnect).
        """
        self._buf += data
        out: list[bytes] = []
        while len(self._buf) >= 5:
            size = int.from_bytes(self._buf[:4], "big", signed=True)
            if size < 5 or size > MAX_MESSAGE_SIZE:
                raise PrimaryProtocolError(
                    f"primary stream: impossible message size {size} (expected 5..{MAX_MESSAGE_SIZE})"
                )
            if len(self._buf) < size:
                break
            out.append(bytes(self._buf[:size]))
            del self._buf[:size]
        return out


class PrimaryClient:
    """A primary (30001) or secondary (30002) connection: reads the version, state and text messages in a
    background thread (UR asks clients to keep reading) and sends URScript programs.

    Args:
        host: controller address.
        port: 30001 (primary: state + all robot messages) or 30002 (secondary: state + version only).
        timeout: seconds to wait for the connection and the version message.
        thread_priority: SCHED_FIFO priority of the reader thread (None: normal scheduling).
        name: the interface's name in messages (default: ``secondary`` on 30002, else ``primary``).
    """

    def __init__(
        self,
        host: str,
        port: int,
        *,
        timeout: float = 2.0,
        thread_priority: int | None = None,
        name: str | None = None,
    ) -> None:
        self.host = host
        self.port = port
        self.name = name or ("secondary" if port == SECONDARY_PORT else "primary")
        self.timeout = timeout
        self.thread_priority = thread_priority
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._cond = threading.Condition()
        self.version: VersionMessage | None = None
        self.state: PrimaryState | None = None
        #: the last KinematicsInfo seen (not every state message carries one)
        self.kinematics: KinematicsInfo | None = None
        self.texts: collections.deque[TextMessage] = collections.deque(maxlen=500)
        self._text_count = 0
        self.error: str | None = None

    def connect(self) -> VersionMessage:
        """Connect and wait for the version message (the controller sends it first).

        Raises:
            ConnectionError: cannot connect, or no version message within the timeout.
        """
        try:
            sock = socket.create_connection((self.host, self.port), timeout=self.timeout)
        except OSError as exc:
            raise ConnectionError(
                f"{self.name} interface: cannot connect to {self.host}:{self.port}: {exc}"
            ) from exc
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.settimeout(None)
        self._sock = sock
        self.error = None
        self._thread = threading.Thread(target=self._read, name=f"ur-primary-{self.port}", daemon=True)
        self._thread.start()
        with self._cond:
            if not self._cond.wait_for(
                lambda: self.version is not None or self.error is not None, self.timeout
            ):
                self.close()
                raise ConnectionError(
                    f"{self.name} interface {self.host}:{self.port}: no version message within "
                    f"{self.timeout} s"
                )
            if self.version is None:
                err = self.error
                self.close()
                raise ConnectionError(f"{self.name} interface {self.host}:{self.port}: {err}")
            return self.version

    def _read(self) -> None:
        if self.thread_priority is not None:
            # Beside a SCHED_FIFO servo thread, a reader that is preempted while it holds the GIL would stall
            # the servo thread: keep it in the real-time class too (it sleeps in recv almost all the time).
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.thread_priority))
            except (OSError, AttributeError) as exc:
                logger.debug("primary reader: SCHED_FIFO refused (%s)", exc)
        splitter = MessageSplitter()
        sock = self._sock
        try:
            while sock is not None:
                data = sock.recv(65536)
                if not data:
                    raise ConnectionError("connection closed by the controller")
                for raw in splitter.feed(data):
                    msg = parse_message(raw)
                    with self._cond:
                        if isinstance(msg, VersionMessage):
                            self.version = msg
                        elif isinstance(msg, TextMessage):
                            self.texts.append(msg)
                            self._text_count += 1
                            logger.debug("controller message: %s", msg.text)
                        elif isinstance(msg, PrimaryState):
                            self.state = msg
                            if msg.kinematics is not None:
                                self.kinematics = msg.kinematics
                        self._cond.notify_all()
        except (OSError, ConnectionError, PrimaryProtocolError) as exc:
            with self._cond:
                self.error = str(exc)
                self._cond.notify_all()

    @property
    def text_count(self) -> int:
        """Number of text messages received so far (use with :meth:`texts_since`)."""
        return self._text_count

    def texts_since(self, count: int) -> list[str]:
        """Texts received after the first ``count`` messages (as far as the buffer still holds them)."""
        with self._cond:
            new = self._text_count - count
            return [m.text for m in list(self.texts)[-new:]] if new > 0 else []

    def wait_text(self, predicate: Callable[[str], bool], timeout: float, since: int = 0) -> str | None:
        """Wait for a text message (received after ``since``) that satisfies ``predicate``; None on
        timeout.
        """
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                for text in self.texts_since(since):
                    if predicate(text):
                        return text
                left = deadline - time.monotonic()
                if left <= 0 or self.error is not None:
                    return None
                self._cond.wait(left)

    def wait_kinematics(self, timeout: float) -> KinematicsInfo | None:
        """The controller's KinematicsInfo (the calibrated DH table), waiting up to ``timeout`` s for the
        first state message that carries one; None when none came (or the link failed)."""
        with self._cond:
            self._cond.wait_for(lambda: self.kinematics is not None or self.error is not None, timeout)
            return self.kinematics

    def send_script(self, program: str) -> None:
        """Send a URScript program (every line newline-terminated, as the controller requires).

        Raises:
            ValueError: the text is not ASCII/UTF-8 program text ending in a newline.
            ConnectionError: not connected or the send failed.
        """
        if not program.endswith("\n"):
            raise ValueError("URScript program must end with a newline")
        if self._sock is None or self.error is not None:
            raise ConnectionError(
                f"{self.name} interface {self.host}:{self.port} is not connected ({self.error})"
            )
        try:
            self._sock.sendall(program.encode("utf-8"))
        except OSError as exc:
            raise ConnectionError(f"{self.name} interface: sending the program failed: {exc}") from exc

    def close(self) -> None:
        """Close the connection. Safe to call twice."""
        sock, self._sock = self._sock, None
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)
            sock.close()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=1.0)
        self._thread = None
