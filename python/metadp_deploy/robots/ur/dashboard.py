"""Dashboard server client (port 29999): one ASCII request line, one reply line.

Protective stops are never unlocked automatically: :meth:`DashboardClient.unlock_protective_stop` exists for
an
explicit operator command only, and nothing in the project calls it on its own.
"""

from __future__ import annotations

import contextlib
import logging
import socket

from metadp_deploy.robots.ur.constants import DASHBOARD_PORT, RobotMode, SafetyMode

logger = logging.getLogger(__name__)

__all__ = ["DashboardClient", "DashboardError"]


class DashboardError(RuntimeError):
    """The dashboard refused a command or answered something unexpected."""


class DashboardClient:
    """A dashboard connection.

    Args:
        host: controller address.
        port: dashboard port.
        timeout: seconds to wait for each reply.
    """

    def __init__(self, host: str, port: int = DASHBOARD_PORT, *, timeout: float = 2.0) -> None:
        self.host = host
        self.port = port
        self.timeout = timeout
        self._sock: socket.socket | None = None
        self._buf = b""
        self.greeting = ""

    def connect(self) -> None:
        """Connect and read the greeting line (a missing greeting is logged, not fatal, as URCL does)."""
        try:
            self._sock = socket.create_connection((self.host, self.port), timeout=self.timeout)
        except OSError as exc:
            raise ConnectionError(f"dashboard: cannot connect to {self.host}:{self.port}: {exc}") from exc
        try:
            self.greeting = self._readline()
        except TimeoutError:
            logger.warning("dashboard %s:%d sent no greeting", self.host, self.port)

    def close(self) -> None:
        """Close the connection. Safe to call twice."""
        if self._sock is not None:
            with contextlib.suppress(OSError):
                self._sock.sendall(b"quit\n")
            self._sock.close()
            self._sock = None

    @property
    def connected(self) -> bool:
        return self._sock is not None

    def _readline(self) -> str:
        if self._sock is None:
            raise ConnectionError("dashboard: not connected")
        while b"\n" not in self._buf:
            chunk = self._sock.recv(4096)
            if not chunk:
                self.close()
                raise ConnectionError(f"dashboard {self.host}:{self.port} closed the connection")
            self._buf += chunk
        line, self._buf = self._buf.split(b"\n", 1)
        return line.decode("utf-8", "replace").strip()

    def command(self, cmd: str) -> str:
        """Send one command line and return the reply line.

        Raises:
            ValueError: ``cmd`` contains a newline (it would be several commands).
            ConnectionError: not connected, or the connection broke.
        """
        if "\n" in cmd or "\r" in cmd:
            raise ValueError(f"dashboard command must be one line, got {cmd!r}")
        if self._sock is None:
            raise ConnectionError("dashboard: not connected (call connect())")
        try:
            self._sock.sendall(cmd.encode("utf-8") + b"\n")
            return self._readline()
        except TimeoutError as exc:
            raise ConnectionError(f"dashboard: no reply to {cmd!r} within {self.timeout} s") from exc
        except OSError as exc:
            self.close()
            raise ConnectionError(f"dashboard: connection broke during {cmd!r}: {exc}") from exc

    def _expect(self, cmd: str, prefix: str) -> str:
        reply = self.command(cmd)
        if not reply.lower().startswith(prefix.lower()):
            raise DashboardError(
                f"dashboard {cmd!r}: expected a reply starting with {prefix!r}, got {reply!r}"
            )
        return reply

    # ---- commands ---------------------------------------------------------------------------------------
    def power_on(self) -> None:
        """``power on``."""
        self._expect("power on", "Powering on")

    def power_off(self) -> None:
        """``power off``."""
        self._expect("power off", "Powering off")

    def brake_release(self) -> None:
        """``brake release``."""
        self._expect("brake release", "Brake releasing")

    def play(self) -> None:
        """``play`` (start the loaded .urp program)."""
        self._expect("play", "Starting program")

    def stop(self) -> None:
        """``stop`` (stop the running program)."""
        self._expect("stop", "Stopped")

    def unlock_protective_stop(self) -> None:
        """``unlock protective stop`` — only on an explicit operator command, never automatically.

        Raises:
            DashboardError: the controller refused (e.g. within 5 s of the stop); the reply is in the message.
        """
        self._expect("unlock protective stop", "Protective stop releasing")

    def close_safety_popup(self) -> None:
        """``close safety popup``."""
        self._expect("close safety popup", "closing safety popup")

    def robot_mode(self) -> RobotMode:
        """``robotmode`` → :class:`RobotMode`."""
        reply = self._expect("robotmode", "Robotmode:")
        name = reply.split(":", 1)[1].strip()
        try:
            return RobotMode[name]
        except KeyError:
            raise DashboardError(f"dashboard robotmode: unknown mode {name!r}") from None

    def safety_mode(self) -> SafetyMode:
        """``safetymode`` → :class:`SafetyMode`."""
        reply = self._expect("safetymode", "Safetymode:")
        name = reply.split(":", 1)[1].strip()
        aliases = {
            "SYSTEM_EMERGENCY_STOP": "SYSTEM_EMERGENCY_STOP",
            "ROBOT_EMERGENCY_STOP": "ROBOT_EMERGENCY_STOP",
        }
        try:
            return SafetyMode[aliases.get(name, name)]
        except KeyError:
            raise DashboardError(f"dashboard safetymode: unknown mode {name!r}") from None

    def program_state(self) -> tuple[str, str]:
        """``programState`` → ``(state, program name)``, state one of STOPPED/PLAYING/PAUSED."""
        reply = self.command("programState")
        state, _, name = reply.partition(" ")
        if state not in ("STOPPED", "PLAYING", "PAUSED"):
            raise DashboardError(f"dashboard programState: unexpected reply {reply!r}")
        return state, name

    def polyscope_version(self) -> str:
        """``PolyscopeVersion`` → the reply text."""
        return self._expect("PolyscopeVersion", "URSoftware")

    def is_in_remote_control(self) -> bool:
        """``is in remote control`` (e-Series 5.6+)."""
        reply = self.command("is in remote control").lower()
        if reply not in ("true", "false"):
            raise DashboardError(f"dashboard 'is in remote control': unexpected reply {reply!r}")
        return reply == "true"
