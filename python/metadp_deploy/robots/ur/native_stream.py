"""The native UR servo stream: the same setpoint slot as :class:`~.servo_stream.ServoStream`, served by a
Rust thread (crate ``urstream``, bound as ``metadp_deploy._pointproc.UrServoStream``) that never takes the
GIL.

The Rust thread owns the hot path: it waits on the realtime socket, parses the frame, takes the setpoint
(the stored target, or the next one of a trajectory sampled at the control period), checks it against the
joint limits and the step limit, sends it over the reverse interface and logs the cycle. It never sends a
setpoint that fails a check: it holds (IDLE) and reports a fault. A storm of late cycles (``storm_late``
within ``storm_window`` cycles) holds too. On a lost realtime connection nothing more is sent.

A Python relay thread, off the hot path, waits for the Rust thread's snapshots with the GIL released,
parses the raw frame in full (:func:`~.realtime.parse_realtime_frame`) and publishes it to the robot, and
forwards the events (the program ended, the link was lost, a fault, a refused SCHED_FIFO) to the robot's
:class:`~.servo_stream.ServoHost` hooks. Readers of the robot state therefore see each frame a little after
its setpoint went out; the setpoint itself never waits for Python.

A servo callback (:meth:`UR3.set_servo_callback`) would run Python in the servo thread, which this stream
exists to avoid: it is refused; hand the stream a trajectory instead (:meth:`UR3.servo_trajectory`).
"""

from __future__ import annotations

import logging
import socket
import threading
from typing import Any

import numpy as np
from numpy.typing import NDArray

from metadp_deploy.robots.base import RobotCommandError, RobotFaultError
from metadp_deploy.robots.ur.constants import ControlMode
from metadp_deploy.robots.ur.realtime import FRAME_LENGTHS, FrameError, FrameSplitter, parse_realtime_frame
from metadp_deploy.robots.ur.reverse import ReverseInterfaceServer
from metadp_deploy.robots.ur.script import clamp_read_timeout_ms
from metadp_deploy.robots.ur.servo_stream import ServoCallback, ServoHost, ServoLimits, ServoLog

logger = logging.getLogger(__name__)

__all__ = ["NativeServoLog", "NativeServoStream", "native_stream_available"]


def _core_class() -> Any:
    from metadp_deploy import _pointproc

    return _pointproc.UrServoStream


def native_stream_available() -> bool:
    """The compiled extension has the native servo stream."""
    try:
        _core_class()
    except (ImportError, AttributeError):
        return False
    return True


class NativeServoLog(ServoLog):
    """The native stream's timing log (the same columns as :class:`ServoLog`), kept by the Rust thread."""

    def __init__(self, stream: NativeServoStream, capacity: int) -> None:
        super().__init__(1)
        self.capacity = capacity
        self._stream = stream

    def record(self, recv: float, send: float, frame_time: float, batch: int, latency: float) -> None:
        raise RuntimeError("the native servo stream records its own cycles")

    def clear(self) -> None:
        core = self._stream.core
        if core is not None:
            core.clear_log()

    def arrays(self) -> dict[str, NDArray[np.float64]]:
        core = self._stream.core
        rows = np.zeros((0, len(self.COLUMNS))) if core is None else np.asarray(core.log_rows())
        return {c: rows[:, i].copy() for i, c in enumerate(self.COLUMNS)}


class NativeServoStream:
    """The servo stream in Rust (see the module docstring); the interface of :class:`ServoStream`.

    Args:
        host: the robot (see :class:`ServoHost`).
        cond: the robot's condition, under which frames are published.
        limits: joint limits and the step limit of every servoj setpoint sent.
        read_timeout_ms: the program's read timeout sent with every message (clamped to the period).
        realtime_priority: SCHED_FIFO priority of the Rust thread (None: normal scheduling); a refusal is
            logged as a warning and the thread runs with normal priority.
        timer_slack_ns: timer slack of the Rust thread, ns (None leaves it).
        spin_s: sleep until this long before the expected frame, then poll without sleeping (0: block).
        storm_late, storm_window: a missed-deadline storm is ``storm_late`` late cycles within the last
            ``storm_window`` (0: no storm check).

    Raises:
        RuntimeError: the compiled extension has no native stream (build it with the ``python`` feature).
    """

    kind = "native"

    def __init__(
        self,
        host: ServoHost,
        cond: threading.Condition,
        *,
        limits: ServoLimits,
        read_timeout_ms: int,
        realtime_priority: int | None = None,
        timer_slack_ns: int | None = 1,
        spin_s: float = 0.0,
        storm_late: int = 25,
        storm_window: int = 250,
    ) -> None:
        if not native_stream_available():
            raise RuntimeError(
                "servo_stream='native' needs metadp_deploy._pointproc with UrServoStream; "
                "rebuild the extension"
            )
        if storm_late < 0 or (storm_late > 0 and storm_window < storm_late):
            raise ValueError(f"storm: need 0 <= late <= window, got {storm_late} in {storm_window}")
        self.host = host
        self.cond = cond
        self.limits = limits
        self.read_timeout_ms = read_timeout_ms
        self.realtime_priority = realtime_priority
        self.timer_slack_ns = timer_slack_ns
        self.spin_s = spin_s
        self.storm_late = storm_late
        self.storm_window = storm_window
        self.core: Any = None
        self._log_capacity = 1 << 16
        self._relay: threading.Thread | None = None
        self._q_reset: NDArray[np.float64] | None = None

    # ---- thread -----------------------------------------------------------------------------------------
    def start(self, rt: socket.socket, splitter: FrameSplitter, name: str = "ur3-servo") -> None:
        """Start the Rust thread on the connected realtime socket ``rt`` (it keeps a duplicate) and the
        relay thread. ``splitter`` is not used: the Rust thread splits frames by the same rules."""
        host = self.host
        poll_ms = max(1, int(host.stale_timeout * 1000))
        self.core = _core_class()(
            rt.fileno(),
            host.period,
            clamp_read_timeout_ms(self.read_timeout_ms, host.period),
            poll_ms,
            self.limits.lower,
            self.limits.upper,
            self.limits.max_step,
            self.realtime_priority,
            self.timer_slack_ns,
            self.spin_s,
            self.storm_late,
            self.storm_window,
            self._log_capacity,
            sorted(FRAME_LENGTHS),
        )
        if self._q_reset is not None:
            self.core.reset(self._q_reset)
        self._relay = threading.Thread(target=self._relay_loop, name=f"{name}-relay", daemon=True)
        self._relay.start()

    def stop(self) -> None:
        if self.core is not None:
            self.core.stop()

    def join(self, timeout: float) -> None:
        if self.core is not None:
            self.core.join(timeout)
        t = self._relay
        if t is not None and t is not threading.current_thread():
            t.join(timeout=timeout)
        self._relay = None

    def _relay_loop(self) -> None:
        core, host = self.core, self.host
        after = 0
        while True:
            snap, events, ended = core.wait(after, 0.1)
            if snap is not None:
                frames, _batch, t_recv, raw = snap
                count, after = frames - after, frames
                try:
                    rt_state = parse_realtime_frame(raw)
                except FrameError:
                    logger.exception("%s: a frame the native stream accepted does not parse", host)
                else:
                    state = host.make_state(rt_state, t_recv)
                    with self.cond:
                        host.publish(state, rt_state, count)
            for kind, message in events:
                if kind == "warning":
                    logger.warning("%s: native servo stream: %s", host, message)
                elif kind == "fault":
                    logger.error("%s: native servo stream holds: %s", host, message)
                elif kind == "program_ended":
                    host.program_ended()
                elif kind == "stopped_by_host":
                    host.program_stopped_by_host()
                elif kind == "link_lost":
                    host.link_lost(message)
            if ended:
                return

    # ---- setpoint slot ----------------------------------------------------------------------------------
    def _require(self) -> Any:
        if self.core is None:
            raise RobotCommandError(f"{self.host}: the native servo stream is not running (connect first)")
        return self.core

    def _call(self, who: str, fn: Any, *args: Any) -> Any:
        try:
            return fn(*args)
        except ValueError as exc:
            raise RobotCommandError(f"{who}: {exc}; nothing sent") from exc
        except RuntimeError as exc:
            if self.core is not None and self.core.fault() is not None:
                raise RobotFaultError(f"{who}: {exc}") from exc
            raise RobotCommandError(f"{who}: {exc}") from exc

    @property
    def mode(self) -> ControlMode:
        return ControlMode.IDLE if self.core is None else ControlMode(self.core.mode())

    @property
    def sent_target(self) -> NDArray[np.float64] | None:
        if self.core is None:
            return None
        q = self.core.sent_target()
        return None if q is None else np.asarray(q, dtype=np.float64)

    @property
    def fault(self) -> str | None:
        """Why the stream holds (an invalid setpoint, a missed-deadline storm), None if it does not."""
        return None if self.core is None else self.core.fault()

    @property
    def stats(self) -> dict[str, int]:
        """The Rust thread's counters (cycles, sent, late_cycles, missed_periods, bad_frames, ...)."""
        return {} if self.core is None else dict(self.core.stats())

    def reset(self, q_now: NDArray[np.float64]) -> None:
        q = np.ascontiguousarray(q_now, dtype=np.float64)
        self._q_reset = q
        if self.core is not None:
            self.core.reset(q)

    def servoj(self, target: NDArray[np.float64], t_call: float, who: str) -> None:
        core = self._require()
        self._call(who, core.servoj, np.ascontiguousarray(target, dtype=np.float64), t_call)

    def speedj(self, qd: NDArray[np.float64], t_call: float, duration: float, who: str) -> None:
        core = self._require()
        self._call(who, core.speedj, np.ascontiguousarray(qd, dtype=np.float64), t_call, t_call + duration)

    def trajectory(
        self,
        times: NDArray[np.float64],
        q: NDArray[np.float64],
        t_call: float,
        limits: ServoLimits,
        q_measured: NDArray[np.float64],
        who: str,
    ) -> int:
        """Stream a joint path; the Rust thread samples and checks it (the rule of
        :func:`~.servo_stream.sample_trajectory`, against the stream's own limits; ``limits`` and
        ``q_measured`` are the robot's and must agree). Returns the number of setpoints."""
        core = self._require()
        t = np.ascontiguousarray(times, dtype=np.float64)
        path = np.ascontiguousarray(q, dtype=np.float64)
        if t.ndim != 1:
            raise RobotCommandError(
                f"{who}: trajectory times must be (n,), got shape {t.shape}; nothing sent"
            )
        if path.ndim != 2:
            raise RobotCommandError(
                f"{who}: trajectory q must be (n, 6), got shape {path.shape}; nothing sent"
            )
        return int(self._call(who, core.trajectory, t, path, t_call))

    @property
    def trajectory_progress(self) -> tuple[int, int] | None:
        if self.core is None:
            return None
        p = self.core.trajectory_progress()
        return None if p is None else (int(p[0]), int(p[1]))

    def hold(self) -> None:
        if self.core is not None:
            self.core.hold()

    def freedrive(self, on: bool) -> None:
        self._require().freedrive(on)

    def end_freedrive(self) -> bool:
        return bool(self._require().end_freedrive())

    def stop_program(self) -> None:
        self._require().stop_program()

    def idle(self) -> None:
        if self.core is not None:
            self.core.idle()

    def set_callback(self, callback: ServoCallback | None) -> None:
        if callback is not None:
            raise RobotCommandError(
                f"{self.host}: a servo callback runs Python in the servo thread, which the native stream "
                "avoids; hand it a trajectory (UR3.servo_trajectory) or use servo_stream='python'"
            )

    def attach_reverse(self, reverse: ReverseInterfaceServer) -> None:
        """The program connected on ``reverse``: the Rust thread sends to it from the next frame on."""
        fd = reverse.fileno()
        if fd < 0:
            raise ConnectionError(f"{self.host}: the control program is not connected")
        self._require().attach_reverse(fd)

    # ---- log ----------------------------------------------------------------------------------------------
    @property
    def log(self) -> ServoLog:
        return NativeServoLog(self, self._log_capacity)

    @log.setter
    def log(self, log: ServoLog) -> None:
        """Start a new log of ``log.capacity`` rows (the rows themselves stay in the Rust thread)."""
        self._log_capacity = log.capacity
        if self.core is not None:
            self.core.clear_log(log.capacity)
