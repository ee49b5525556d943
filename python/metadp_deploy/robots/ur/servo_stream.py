"""The UR3 servo stream: realtime frame → setpoint → reverse-interface send, in one thread.

The stream owns the setpoint slot that :class:`~metadp_deploy.robots.ur.ur3.UR3`'s command methods write
(mode, six values, when the target came, the speedj deadline, the pending freedrive action, the last servoj
target sent) and the thread that answers every realtime frame (125 Hz on a CB3, 500 Hz on an e-Series):
parse the frame, publish the state to the robot, send the current setpoint over the reverse interface,
and record the cycle in a :class:`ServoLog`.

The slot is guarded by the robot's condition (``cond``): a target is picked up and the frame published under
one lock, so a target stored in reply to a frame always goes out with a later frame.

The robot side of the contract is :class:`ServoHost`.
"""

from __future__ import annotations

import ctypes
import dataclasses
import logging
import math
import os
import select
import socket
import threading
import time
from collections.abc import Callable
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from metadp_deploy.robots.base import RobotCommandError, RobotState
from metadp_deploy.robots.ur.constants import ControlMode, FreedriveAction
from metadp_deploy.robots.ur.realtime import FrameSplitter, RealtimeState
from metadp_deploy.robots.ur.reverse import ReverseInterfaceError, ReverseInterfaceServer, pack_message
from metadp_deploy.robots.ur.script import clamp_read_timeout_ms

logger = logging.getLogger(__name__)

__all__ = [
    "ServoCallback",
    "ServoHost",
    "ServoLimits",
    "ServoLog",
    "ServoStream",
    "sample_trajectory",
    "set_timer_slack",
]

ServoCallback = Callable[[RobotState], NDArray[np.float64] | None]


@dataclasses.dataclass(frozen=True)
class ServoLimits:
    """What every servoj setpoint of a stream is checked against: joint limits ``lower``/``upper`` ``(6,)``
    rad and the largest joint step per control period ``max_step`` ``(6,)`` rad (``inf``: unchecked)."""

    lower: NDArray[np.float64]
    upper: NDArray[np.float64]
    max_step: NDArray[np.float64]

    def __post_init__(self) -> None:
        for name in ("lower", "upper", "max_step"):
            v = np.asarray(getattr(self, name), dtype=np.float64)
            if v.shape != (6,):
                raise ValueError(f"servo limits: {name} must have shape (6,), got {v.shape}")
            object.__setattr__(self, name, v)
        if not (np.all(np.isfinite(self.lower)) and np.all(np.isfinite(self.upper))):
            raise ValueError("servo limits: joint limits must be finite")
        if np.any(self.lower >= self.upper):
            raise ValueError("servo limits: every lower joint limit must be below its upper one")
        if not np.all(self.max_step > 0):
            raise ValueError(f"servo limits: max_step must be > 0 rad, got {self.max_step.tolist()}")

    def check_step(self, start: NDArray[np.float64], to: NDArray[np.float64], what: str) -> None:
        """Raise ValueError if ``to`` is more than one step from ``start`` on a joint."""
        d = np.abs(to - start)
        bad = np.nonzero(d > self.max_step * (1.0 + 1e-9))[0]
        if bad.size:
            j = int(bad[0])
            raise ValueError(
                f"{what}: joint {j} steps {d[j]:.6f} rad in one period, "
                f"over its limit {self.max_step[j]:.6f} rad"
            )


def sample_trajectory(
    times: NDArray[np.float64], q: NDArray[np.float64], period: float, limits: ServoLimits
) -> NDArray[np.float64]:
    """The setpoints ``(m, 6)`` rad of a joint path sampled at the control period, every one checked.

    The path is ``times`` ``(n,)`` s from its start (``times[0] == 0``, strictly increasing) and ``q``
    ``(n, 6)`` rad. Setpoint ``k`` is the linear interpolation at ``min((k + 1) * period, T)`` with
    ``m = ceil(T / period)`` (one setpoint for a one-point path), so the last one is ``q[-1]``. The native
    stream (crate ``urstream``, ``trajectory::sample``) samples by the same rule.

    Raises:
        ValueError: wrong shapes, NaN, times not starting at 0 or not increasing, a point outside the joint
            limits, or a step between setpoints over ``limits.max_step``.
    """
    t = np.asarray(times, dtype=np.float64)
    path = np.asarray(q, dtype=np.float64)
    if not (math.isfinite(period) and period > 0):
        raise ValueError(f"trajectory: period must be > 0 s, got {period}")
    if t.ndim != 1 or t.size == 0:
        raise ValueError(f"trajectory: times must be a non-empty (n,) array, got shape {t.shape}")
    if path.shape != (t.size, 6):
        raise ValueError(f"trajectory: q must have shape ({t.size}, 6), got {path.shape}")
    if t[0] != 0.0:
        raise ValueError(f"trajectory: times[0] must be 0 s, got {t[0]}")
    if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
        raise ValueError("trajectory: times must be finite and strictly increasing")
    bad_rows = np.nonzero(~np.all(np.isfinite(path), axis=1))[0]
    if bad_rows.size:
        raise ValueError(f"trajectory point {int(bad_rows[0])}: not finite ({path[bad_rows[0]].tolist()})")
    outside = np.nonzero(np.any((path < limits.lower) | (path > limits.upper), axis=1))[0]
    if outside.size:
        i = int(outside[0])
        raise ValueError(f"trajectory point {i}: {path[i].round(6).tolist()} is outside the joint limits")
    total = float(t[-1])
    m = 1 if t.size == 1 else max(1, math.ceil(total / period - 1e-9))
    if t.size == 1:
        out = path[:1].copy()
    else:
        ts = np.minimum(np.arange(1, m + 1) * period, total)
        out = np.stack([np.interp(ts, t, path[:, j]) for j in range(6)], axis=1)
    steps = np.abs(np.diff(np.vstack([path[:1], out]), axis=0))
    over = np.nonzero(np.any(steps > limits.max_step * (1.0 + 1e-9), axis=1))[0]
    if over.size:
        k = int(over[0])
        j = int(np.argmax(steps[k] / limits.max_step))
        raise ValueError(
            f"trajectory setpoint {k}: joint {j} steps {steps[k, j]:.6f} rad in one period, over its limit "
            f"{limits.max_step[j]:.6f} rad"
        )
    return out


class ServoLog:
    """Per-cycle timing of the servo thread, in a ring of ``capacity`` entries (host monotonic seconds).

    Columns: ``recv`` (frame received), ``send`` (setpoint sent, nan if none), ``frame_time`` (the frame's
    ``test_value``: the emulator's send time; 0 on a real controller), ``batch`` (frames that arrived
    together: > 1 means the thread woke late and skipped periods), ``latency`` (for the first send of a new
    target: send time minus the :meth:`UR3.servo_joints` call, else nan).
    """

    COLUMNS = ("recv", "send", "frame_time", "batch", "latency")

    def __init__(self, capacity: int = 1 << 16) -> None:
        if capacity < 1:
            raise ValueError(f"ServoLog capacity: expected >= 1, got {capacity}")
        self.capacity = capacity
        self._data = np.full((capacity, len(self.COLUMNS)), np.nan)
        self._n = 0

    def record(self, recv: float, send: float, frame_time: float, batch: int, latency: float) -> None:
        row = self._data[self._n % self.capacity]
        row[0], row[1], row[2], row[3], row[4] = recv, send, frame_time, batch, latency
        self._n += 1

    def clear(self) -> None:
        self._n = 0

    def arrays(self) -> dict[str, NDArray[np.float64]]:
        """The recorded cycles in order, one ``(n,)`` array per column."""
        n = min(self._n, self.capacity)
        start = self._n % self.capacity if self._n > self.capacity else 0
        rows = np.roll(self._data[:n], -start, axis=0) if start else self._data[:n].copy()
        return {c: rows[:, i] for i, c in enumerate(self.COLUMNS)}


def set_timer_slack(ns: int) -> None:
    """Set the calling thread's timer slack (Linux ``prctl(PR_SET_TIMERSLACK)``), ns (logged if refused)."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(29, ctypes.c_ulong(ns), 0, 0, 0)  # PR_SET_TIMERSLACK
    except (OSError, AttributeError):
        logger.debug("timer slack: prctl not available")


class ServoHost(Protocol):
    """What a servo stream needs from the robot it streams for (all called from the servo thread)."""

    @property
    def period(self) -> float:
        """Control period, s."""
        ...

    @property
    def stale_timeout(self) -> float:
        """Seconds after which a state is stale (the loop's poll timeout)."""
        ...

    @property
    def program_active(self) -> bool:
        """The control program is connected and streaming."""
        ...

    @property
    def reverse(self) -> ReverseInterfaceServer | None:
        """The reverse-interface server the control program is connected to."""
        ...

    def make_state(self, rt: RealtimeState, t: float) -> RobotState:
        """The robot state of a parsed frame received at monotonic time ``t``."""
        ...

    def publish(self, state: RobotState, rt: RealtimeState, frames: int) -> None:
        """Make a received frame visible to the robot's readers (called holding ``cond``)."""
        ...

    def store_target(self, q: NDArray[np.float64], t_call: float) -> None:
        """Validate and store a servo callback's target (raises RobotCommandError when refused)."""
        ...

    def program_stopped_by_host(self) -> None:
        """The STOPPED message went out: the program ends now."""
        ...

    def program_ended(self) -> None:
        """The control program closed the reverse interface or its connection broke."""
        ...

    def link_lost(self, reason: str) -> None:
        """The realtime connection failed; nothing further may be sent."""
        ...


class ServoStream:
    """The Python servo stream: the setpoint slot and the thread that answers each realtime frame.

    Args:
        host: the robot (see :class:`ServoHost`).
        cond: the robot's condition; guards the slot and the published state.
        read_timeout_ms: the program's read timeout sent with every message (clamped to the period).
        spin_s: sleep until this long before the expected frame, then poll without sleeping (0: block).
        realtime_priority: SCHED_FIFO priority of the thread (None: normal scheduling); a refusal is
            logged and the thread runs with normal priority.
        timer_slack_ns: timer slack of the thread, ns (None leaves it).
    """

    kind = "python"

    def __init__(
        self,
        host: ServoHost,
        cond: threading.Condition,
        *,
        read_timeout_ms: int,
        spin_s: float = 0.0,
        realtime_priority: int | None = None,
        timer_slack_ns: int | None = 1,
    ) -> None:
        self.host = host
        self.cond = cond
        self.read_timeout_ms = read_timeout_ms
        self.spin_s = spin_s
        self.realtime_priority = realtime_priority
        self.timer_slack_ns = timer_slack_ns
        self.log = ServoLog()
        self._splitter = FrameSplitter()
        self._thread: threading.Thread | None = None
        self._running = False
        self._rt: socket.socket | None = None
        # the setpoint slot (guarded by cond)
        self._mode = ControlMode.IDLE
        self._values: tuple[float, ...] = (0.0,) * 6
        self._target_time = math.nan
        self._target_sent = True
        self._speed_deadline = math.inf  # SPEEDJ: monotonic time after which zero speed is sent
        # the last servoj target actually sent: what the controller compares the next one against
        self._sent_target: NDArray[np.float64] | None = None
        self._freedrive_action = FreedriveAction.NOOP
        self._callback: ServoCallback | None = None
        # a sampled trajectory (m, 6) and the index of its next setpoint (guarded by cond)
        self._traj: NDArray[np.float64] | None = None
        self._traj_next = 0

    # ---- thread -----------------------------------------------------------------------------------------
    def start(self, rt: socket.socket, splitter: FrameSplitter, name: str = "ur3-servo") -> None:
        """Start answering the frames of the connected realtime socket ``rt``."""
        self._rt = rt
        self._splitter = splitter
        self._running = True
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Tell the thread to end (it does once the realtime socket is shut down or its poll returns)."""
        self._running = False

    def join(self, timeout: float) -> None:
        t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(timeout=timeout)
        self._thread = None

    # ---- setpoint slot ----------------------------------------------------------------------------------
    @property
    def mode(self) -> ControlMode:
        return self._mode

    @property
    def sent_target(self) -> NDArray[np.float64] | None:
        """``(6,)`` rad: the last servoj target sent (None before the first, or after a stop or speedj)."""
        with self.cond:
            return None if self._sent_target is None else self._sent_target.copy()

    @property
    def freedrive_delivered(self) -> bool:
        """No freedrive action is waiting to be sent."""
        return self._freedrive_action == FreedriveAction.NOOP

    def reset(self, q_now: NDArray[np.float64]) -> None:
        """A program is about to start: idle, every stored setpoint and hold target is ``q_now``."""
        with self.cond:
            self._mode = ControlMode.IDLE
            self._values = tuple(float(v) for v in q_now)
            self._target_sent = True
            self._speed_deadline = math.inf
            self._sent_target = None
            self._freedrive_action = FreedriveAction.NOOP
            self._callback = None
            self._traj = None

    def servoj(self, target: NDArray[np.float64], t_call: float, who: str) -> None:
        """Store a validated servoj target ``(6,)`` rad that came at monotonic ``t_call``."""
        with self.cond:
            if self._mode == ControlMode.FREEDRIVE:
                raise RobotCommandError(
                    f"{who}: in freedrive; call freedrive(False) before streaming targets"
                )
            self._traj = None
            self._mode = ControlMode.SERVOJ
            self._values = tuple(float(v) for v in target)
            self._target_time = t_call
            self._target_sent = False

    def speedj(self, qd: NDArray[np.float64], t_call: float, duration: float, who: str) -> None:
        """Store validated joint speeds ``(6,)`` rad/s, zero speed after ``duration`` s."""
        with self.cond:
            if self._mode == ControlMode.FREEDRIVE:
                raise RobotCommandError(f"{who}: in freedrive; call freedrive(False) first")
            self._traj = None
            self._mode = ControlMode.SPEEDJ
            self._values = tuple(float(v) for v in qd)
            self._target_time = t_call
            self._speed_deadline = t_call + duration
            self._target_sent = False

    def hold(self) -> None:
        """Idle (the program holds the last setpoint), unless in freedrive."""
        with self.cond:
            self._traj = None
            if self._mode != ControlMode.FREEDRIVE:
                self._mode = ControlMode.IDLE

    def freedrive(self, on: bool) -> None:
        """Queue the freedrive START (enter freedrive) or STOP action."""
        with self.cond:
            if on:
                self._traj = None
                self._mode = ControlMode.FREEDRIVE
                self._freedrive_action = FreedriveAction.START
                self._sent_target = None
            elif self._mode == ControlMode.FREEDRIVE:
                self._freedrive_action = FreedriveAction.STOP

    def end_freedrive(self) -> bool:
        """Idle once the STOP action went out; True if it did."""
        with self.cond:
            if self._freedrive_action == FreedriveAction.NOOP:
                self._mode = ControlMode.IDLE
                return True
            return False

    def stop_program(self) -> None:
        """Send STOPPED from the next frame on (the program brakes and ends)."""
        with self.cond:
            self._traj = None
            self._mode = ControlMode.STOPPED

    def idle(self) -> None:
        with self.cond:
            self._traj = None
            self._mode = ControlMode.IDLE

    def trajectory(
        self,
        times: NDArray[np.float64],
        q: NDArray[np.float64],
        t_call: float,
        limits: ServoLimits,
        q_measured: NDArray[np.float64],
        who: str,
    ) -> int:
        """Stream a joint path (see :func:`sample_trajectory`) from the next frame on, one setpoint per
        frame, then hold its last point. A late cycle delays the rest of the path by a period; no setpoint
        is skipped. Returns the number of setpoints.

        Raises:
            RobotCommandError: the path is invalid, its first setpoint is more than one step from the
                last target sent (or ``q_measured`` when none was), or the stream is in freedrive.
        """
        try:
            setpoints = sample_trajectory(times, q, self.host.period, limits)
        except ValueError as exc:
            raise RobotCommandError(f"{who}: {exc}; nothing sent") from exc
        with self.cond:
            if self._mode == ControlMode.FREEDRIVE:
                raise RobotCommandError(f"{who}: in freedrive; call freedrive(False) first")
            ref = (
                self._sent_target
                if (self._mode == ControlMode.SERVOJ and self._sent_target is not None)
                else None
            )
            try:
                limits.check_step(
                    q_measured if ref is None else ref, setpoints[0], "trajectory start (from the arm)"
                )
            except ValueError as exc:
                raise RobotCommandError(f"{who}: {exc}; nothing sent") from exc
            self._mode = ControlMode.SERVOJ
            self._values = tuple(float(v) for v in setpoints[-1])
            self._target_time = t_call
            self._target_sent = False
            self._traj = setpoints
            self._traj_next = 0
        return int(setpoints.shape[0])

    @property
    def trajectory_progress(self) -> tuple[int, int] | None:
        """``(setpoints sent, setpoints)`` of the current trajectory, None without one."""
        with self.cond:
            return None if self._traj is None else (self._traj_next, int(self._traj.shape[0]))

    def set_callback(self, callback: ServoCallback | None) -> None:
        self._callback = callback

    def attach_reverse(self, reverse: ReverseInterfaceServer) -> None:
        """The program connected: this stream sends through ``reverse`` itself (nothing to hand over)."""

    # ---- the loop ---------------------------------------------------------------------------------------
    def _loop(self) -> None:
        host = self.host
        if self.timer_slack_ns is not None:
            set_timer_slack(self.timer_slack_ns)
        if self.realtime_priority is not None:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.realtime_priority))
            except (OSError, AttributeError) as exc:
                logger.warning(
                    "%s: SCHED_FIFO %d refused (%s); running with normal priority",
                    host,
                    self.realtime_priority,
                    exc,
                )
        rt = self._rt
        if rt is None:
            return
        poller = select.poll()
        poller.register(rt.fileno(), select.POLLIN)
        expected_next = 0.0
        try:
            while self._running:
                period = host.period
                if self.spin_s > 0 and expected_next > 0:
                    wake = expected_next - self.spin_s
                    now = time.monotonic()
                    if wake > now:
                        time.sleep(wake - now)
                    spin_until = expected_next + period
                    while time.monotonic() < spin_until and not poller.poll(0):
                        pass
                events = poller.poll(max(1, int(host.stale_timeout * 1000)))
                if not self._running:
                    return
                if not events:
                    continue  # stale: read_state/wait_state report it
                data = rt.recv(65536)
                if not data:
                    raise ConnectionError("realtime connection closed by the controller")
                t_recv = time.monotonic()
                states = self._splitter.feed(data)
                if not states:
                    continue
                rt_state = states[-1]
                expected_next = t_recv + period
                state = host.make_state(rt_state, t_recv)
                t_send, latency = self._send_setpoint(state, rt_state, len(states))
                self.log.record(t_recv, t_send, rt_state.test_value, len(states), latency)
        except (OSError, ConnectionError) as exc:
            host.link_lost(str(exc) or type(exc).__name__)

    def _send_setpoint(self, state: RobotState, rt_state: RealtimeState, frames: int) -> tuple[float, float]:
        """Send this cycle's message and publish the frame.

        The target for this frame is picked up and the frame published to the waiters of wait_state() under
        one lock: a target stored in reply to the frame therefore always goes out with a later frame. (Waking
        the waiters first let a fast reply overtake the target about to be sent, which was then never sent;
        the next step implied a jump of two periods and was refused as too fast.)

        Returns:
            ``(send time, new-target latency)``, NaN when nothing was sent.
        """
        host = self.host
        reverse = host.reverse
        if not host.program_active or reverse is None:
            with self.cond:
                host.publish(state, rt_state, frames)
            return math.nan, math.nan
        if reverse.poll_closed():
            with self.cond:
                host.publish(state, rt_state, frames)
            host.program_ended()
            return math.nan, math.nan
        callback = self._callback
        if callback is not None:
            try:
                q = callback(state)
                if q is not None:
                    host.store_target(q, time.monotonic())
            except Exception:
                logger.exception("%s: servo callback failed; holding the last target and removing it", host)
                self._callback = None
        with self.cond:
            mode = self._mode
            values = self._values
            fresh = not self._target_sent
            t_target = self._target_time
            self._target_sent = True
            if mode == ControlMode.FREEDRIVE:
                values = (float(self._freedrive_action), 0.0, 0.0, 0.0, 0.0, 0.0)
                self._freedrive_action = FreedriveAction.NOOP
            elif mode == ControlMode.SERVOJ:
                traj = self._traj
                if traj is not None:
                    values = tuple(float(v) for v in traj[min(self._traj_next, traj.shape[0] - 1)])
                    self._traj_next = min(self._traj_next + 1, traj.shape[0])
                self._sent_target = np.array(values)
            elif mode == ControlMode.SPEEDJ:
                self._sent_target = None  # the controller leaves servo mode: the next servoj starts from q
                if time.monotonic() > self._speed_deadline:
                    values = (0.0,) * 6  # the deadline passed without a new command: decelerate to rest
            host.publish(state, rt_state, frames)
        timeout = clamp_read_timeout_ms(self.read_timeout_ms, host.period)
        try:
            msg = pack_message(timeout, values, mode, scaled=mode != ControlMode.FREEDRIVE)
            reverse.send(msg)
        except ReverseInterfaceError:
            host.program_ended()
            return math.nan, math.nan
        t_send = time.monotonic()
        if mode == ControlMode.STOPPED:
            host.program_stopped_by_host()
        return t_send, (t_send - t_target) if fresh else math.nan
