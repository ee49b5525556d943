"""Host side of the reverse interface: the server the control program connects back to.

Messages are 8 big-endian int32 (see :mod:`.script`): read timeout (ms), six values × 1e6, control mode.
"""

from __future__ import annotations

import contextlib
import logging
import math
import socket
import struct
import time

from metadp_deploy.robots.ur.constants import REVERSE_MULT, ControlMode

logger = logging.getLogger(__name__)

__all__ = ["ReverseInterfaceError", "ReverseInterfaceServer", "pack_message"]

_INT32 = 2**31 - 1
_MSG = struct.Struct(">8i")


class ReverseInterfaceError(ConnectionError):
    """The control program is not connected, or its connection broke."""


def pack_message(
    timeout_ms: int, values: tuple[float, ...] | list[float], mode: ControlMode, *, scaled: bool = True
) -> bytes:
    """The 32-byte message; raises ValueError (nothing sent) for non-finite or out-of-range values.

    Args:
        timeout_ms: read timeout for the program's next read, ms (> 0).
        values: six values in SI units (rad, rad/s), scaled by 1e6 and rounded; or, with ``scaled=False``,
            integer control words sent as they are (the freedrive action).
        mode: the control mode.
    """
    if len(values) != 6:
        raise ValueError(f"reverse message: expected 6 values, got {len(values)}")
    if not 0 < timeout_ms <= _INT32:
        raise ValueError(f"reverse message: timeout_ms must be > 0, got {timeout_ms}")
    ints = []
    for i, v in enumerate(values):
        if not math.isfinite(v):
            raise ValueError(f"reverse message: value {i} is not finite ({v!r})")
        word = round(v * REVERSE_MULT) if scaled else round(v)
        if abs(word) > _INT32:
            raise ValueError(f"reverse message: value {i} = {v} does not fit the int32 fixed-point range")
        ints.append(word)
    return _MSG.pack(int(timeout_ms), *ints, int(mode))


class ReverseInterfaceServer:
    """Listens for the control program's connection and sends it messages.

    Args:
        host: address to listen on (the host's address on the robot's network; loopback for the emulator).
        port: port (0: a free one; the program is rendered with :attr:`port`).
    """

    def __init__(self, host: str, port: int = 0) -> None:
        self._listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self._listener.bind((host, port))
        except OSError as exc:
            self._listener.close()
            raise ReverseInterfaceError(f"reverse interface: cannot listen on {host}:{port}: {exc}") from exc
        self._listener.listen(1)
        self.host = host
        self.port: int = self._listener.getsockname()[1]
        self._conn: socket.socket | None = None
        self.messages_sent = 0

    @property
    def connected(self) -> bool:
        """The program is connected (as far as the last send/poll knows)."""
        return self._conn is not None

    def fileno(self) -> int:
        """The descriptor of the program's connection (-1 when none is connected)."""
        conn = self._conn
        return -1 if conn is None else conn.fileno()

    def accept(self, timeout: float) -> None:
        """Wait up to ``timeout`` s for the program to connect; replaces an older connection.

        Raises:
            ReverseInterfaceError: nothing connected in time.
        """
        self.drop()
        self._listener.settimeout(timeout)
        deadline = time.monotonic() + timeout
        try:
            conn, addr = self._listener.accept()
        except TimeoutError:
            raise ReverseInterfaceError(
                f"reverse interface: the control program did not connect to {self.host}:{self.port} "
                f"within {timeout:.1f} s"
            ) from None
        finally:
            self._listener.settimeout(None)
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        conn.setblocking(False)
        self._conn = conn
        logger.debug(
            "reverse interface: program connected from %s:%d after %.3f s",
            *addr,
            timeout - (deadline - time.monotonic()),
        )

    def poll_closed(self) -> bool:
        """True if the program closed its end (checked without blocking); drops the connection then."""
        conn = self._conn
        if conn is None:
            return True
        try:
            data = conn.recv(64, socket.MSG_DONTWAIT)
        except BlockingIOError:
            return False
        except OSError:
            self.drop()
            return True
        if not data:
            self.drop()
            return True
        return False  # the program sent something (it does not normally); ignore it

    def send(self, message: bytes) -> None:
        """Send one packed message. Raises ReverseInterfaceError if the program is gone (nothing is
        retried).
        """
        conn = self._conn
        if conn is None:
            raise ReverseInterfaceError("reverse interface: the control program is not connected")
        try:
            sent = conn.send(message)
        except BlockingIOError:
            sent = 0
        except OSError as exc:
            self.drop()
            raise ReverseInterfaceError(
                f"reverse interface: connection to the control program broke: {exc}"
            ) from exc
        if sent != len(message):
            # The program stopped reading (a 32-byte message cannot otherwise be cut): treat it as gone.
            self.drop()
            raise ReverseInterfaceError("reverse interface: the control program stopped reading its socket")
        self.messages_sent += 1

    def drop(self) -> None:
        """Close the program connection (keep listening)."""
        conn, self._conn = self._conn, None
        if conn is not None:
            with contextlib.suppress(OSError):
                conn.shutdown(socket.SHUT_RDWR)
            conn.close()

    def close(self) -> None:
        """Close everything."""
        self.drop()
        self._listener.close()
