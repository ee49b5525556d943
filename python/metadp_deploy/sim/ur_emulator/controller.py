"""The emulated UR controller: the control clock, motion semantics, safety, programs.

One control thread runs at the controller rate (125 Hz for a CB3 version, 500 Hz for e-Series). Each cycle it
advances the active motion (servoj, speedj, stopj, movej/movel, hold, freedrive), checks safety, commands the
plant, steps it, and hands a realtime frame to the servers. URScript programs run in their own thread
(:mod:`.urscript`); their motion calls block on the control clock, as on a real controller.

**servoj** (UR semantics, modelled): ``servoj(q, t, lookahead_time=L, gain=G)`` makes ``q`` the servo target
for the next ``t`` seconds and blocks for ``t`` (rounded to whole cycles, at least one). The commanded
position
follows a reference that moves linearly from the previous target to ``q`` over ``t``, through a second-order
servo: ``q̈ = G·(r − q) − G·L·(q̇ − ṙ)``. So the gain is the P term (natural frequency √G) and the lookahead
damps by projecting the position forward by velocity × L (damping ratio √G·L/2: 0.87 at UR's defaults
G=300, L=0.1; 0.67 at G=2000, L=0.03; a low gain with a short lookahead rings, as UR warns).

**Safety** (protective stop: safety mode PROTECTIVE_STOP, the program is stopped, the arm brakes at
:data:`PROTECTIVE_STOP_DECEL`): a non-finite value (NaN, inf) in any motion command, a servoj/speedj
setpoint that implies a joint speed over the limit (the jump
from the previous target divided by ``t``), a target outside the joint limits, or a speed/move that would
leave
them. Only the dashboard's ``unlock protective stop`` clears it, and not before ``unlock_delay`` seconds.

**Records for tests and runs**: :class:`ControllerStats` counts every protective stop (and those caused by
a commanded setpoint or motion, as opposed to :meth:`Controller.trigger_protective_stop`), keeps their
reasons, and the largest joint speed any servoj/speedj setpoint implied (rad/s and as a fraction of that
joint's limit). When a stop (stopj, a protective stop, a program's end) has brought the arm to rest, the
controller holds the *measured* joints, as a real arm's stiff joint servos do (a twin arm blocked by an
obstacle would otherwise keep a target far from where it is).

**Clock** (``lockstep``): in real time (the default) a cycle runs every period of wall-clock time. In
lock-step mode (a deterministic twin) the clock runs a cycle as soon as the running program has consumed
the host's reply to the previous frame and waits on the clock again (its next ``servoj``/``sync``/motion
call): the controller time, the plant and the host's setpoints then advance together, one cycle per reply,
however fast or slow the host is. Before the program first waits on the clock (it is still connecting) and
while no program runs, cycles follow the wall clock as in real time, so a host that stops answering still
meets the program's own read timeout (wall time) and the stop that follows. A program that neither waits on
the clock nor ends within ``lockstep_timeout`` s (wall) gets the cycle anyway; such cycles are counted
(:attr:`ControllerStats.lockstep_timeouts`). The frames' controller time is then cycles × period. An
in-process host may also set :attr:`Controller.lockstep_gate` (the twin run does: "the host has answered the
last frame with its next setpoint"), so that what the host sends in reply to frame *k* does not depend on
whether its servo loop or this clock ran first; it waits at most ``gate_timeout`` s (wall, 2 s), also counted
(:attr:`ControllerStats.lockstep_idle_timeouts` apart, those while the twin is frozen, below: harmless).
A program's socket read timeouts are at least :data:`LOCKSTEP_READ_TIMEOUT_FLOOR` (2 s, wall) in lock-step
mode: a wall-clock 200 ms would end the program of a host that is merely slow.
:attr:`Controller.lockstep_pause` (lock-step only) freezes the twin: while it returns True a cycle neither
advances the motion nor steps the plant; the frames go on (the same state, the controller time advancing).
The twin run sets it while its arm is idle, so how long the policy computes does not change what it sees.

**Missed periods**: in a servoj stream, each cycle between the end of one call's commanded time and the next
call is counted as missed (:attr:`ControllerStats.missed_servo_cycles`); a stream that simply ends is not.
A real controller's program thread never misses a cycle; this emulator's can, on a loaded host, and the host
has meanwhile sent one message per frame, which would then wait in the socket and run one cycle late each,
for the rest of the stream. So (real-time clock) after a gap of k cycles the next k servoj calls (at most
:data:`MAX_CATCH_UP`) return without waiting for a cycle: the queued setpoints are taken in the cycle the
program is in, the newest last, as a controller that had not fallen behind would have run them.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
import os
import threading
import time
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from metadp_deploy.robots.ur._geometry import (
    matrix_to_pose6,
    matrix_to_quat,
    pose6_to_matrix,
    quat_to_matrix,
    quat_to_rotvec,
    rotvec_to_quat,
)
from metadp_deploy.robots.ur.constants import (
    CB3_PERIOD,
    E_SERIES_PERIOD,
    ProgramState,
    RobotMode,
    SafetyMode,
)
from metadp_deploy.robots.ur.realtime import expected_frame_length
from metadp_deploy.sim.ur_emulator import frames
from metadp_deploy.sim.ur_emulator.controller_io import ControllerIO
from metadp_deploy.sim.ur_emulator.plants import DEFAULT_TCP_OFFSET_Z, EmulatorPlant
from metadp_deploy.sim.ur_emulator.urscript import (
    Interpreter,
    Program,
    ProgramHalted,
    ScriptRuntimeError,
    ScriptSyntaxError,
    parse_program,
)

logger = logging.getLogger(__name__)

__all__ = ["PROTECTIVE_STOP_DECEL", "Controller", "ControllerStats"]

#: Joint deceleration of a protective stop, rad/s² (a category-2 stop that keeps power).
PROTECTIVE_STOP_DECEL = 20.0
#: Deceleration when a program ends while the arm moves, rad/s².
PROGRAM_END_DECEL = 4.0
#: Lock-step: the shortest socket read timeout of a program, s of wall time. The controller time stands still
#: while the clock waits for the host, so a 200 ms read timeout on the wall clock would end the program when a
#: loaded host is merely slow; a host that really stops answering still ends it, 2 s later.
LOCKSTEP_READ_TIMEOUT_FLOOR = 2.0
#: Tolerance on speed limits before a protective stop (numerical round-off of fixed-point setpoints).
SPEED_TOLERANCE = 1.02
#: Most servoj calls that return without waiting for a cycle once the program fell behind ("Missed periods")
MAX_CATCH_UP = 50


@dataclasses.dataclass
class ControllerStats:
    """Counters of the control clock (read with :meth:`Controller.stats`).

    ``overruns`` counts the cycles the clock skipped; ``close_frames`` the realtime frames sent less than half
    a period after the previous one (a late cycle caught up: a client wakes once for two frames).
    """

    cycles: int = 0
    overruns: int = 0
    close_frames: int = 0
    servo_cycles: int = 0
    missed_servo_cycles: int = 0
    servoj_calls: int = 0
    programs_started: int = 0
    protective_stops: int = 0
    protective_stops_by_setpoints: int = 0
    protective_stop_reasons: tuple[str, ...] = ()
    max_implied_joint_speed: float = 0.0
    max_implied_speed_ratio: float = 0.0
    lockstep_timeouts: int = 0
    lockstep_idle_timeouts: int = 0


# ---- motions -----------------------------------------------------------------------------------------------
@dataclasses.dataclass
class _Hold:
    q: NDArray[np.float64]


@dataclasses.dataclass
class _Servo:
    prev: NDArray[np.float64]
    target: NDArray[np.float64]
    t: float
    lookahead: float
    gain: float
    registered_cycle: int = 0
    cycles: int = 1
    elapsed: float = 0.0
    changed_at: float = 0.0  # Controller.now() when the target last changed (a program may repeat it)


@dataclasses.dataclass
class _Speed:
    qd: NDArray[np.float64]
    a: float
    until_cycle: int


@dataclasses.dataclass
class _Stop:
    a: float | NDArray[np.float64]  # rad/s², one value or one per joint (stopl)


@dataclasses.dataclass
class _Traj:
    samples: NDArray[np.float64]  # (n, 6), one per cycle at full speed
    start: NDArray[np.float64]  # (6,) the commanded joints before the first sample
    pos: float = 0.0  # samples consumed, advanced by the speed slider's fraction per cycle


@dataclasses.dataclass
class _Freedrive:
    guide: NDArray[np.float64] | None = None


_Motion = _Hold | _Servo | _Speed | _Stop | _Traj | _Freedrive


def _trapezoid(
    distance: float, v: float, a: float, period: float, duration: float = 0.0
) -> NDArray[np.float64]:
    """Samples of a rest-to-rest trapezoidal profile over ``distance`` at each cycle, normalised to [0, 1]."""
    if distance <= 0:
        return np.ones(1)
    if duration > 0:
        disc = (a * duration) ** 2 - 4 * a * distance
        if disc >= 0:
            v = (
                min(v, (a * duration - math.sqrt(disc)) / 2)
                if v > 0
                else (a * duration - math.sqrt(disc)) / 2
            )
    t_acc = v / a
    if v * t_acc >= distance:  # triangle
        t_acc = math.sqrt(distance / a)
        v = a * t_acc
        total = 2 * t_acc
    else:
        total = 2 * t_acc + (distance - v * t_acc) / v
    n = max(1, math.ceil(total / period))
    ts = np.arange(1, n + 1) * period
    s = np.where(
        ts < t_acc,
        0.5 * a * ts**2,
        np.where(
            ts < total - t_acc,
            0.5 * a * t_acc**2 + v * (ts - t_acc),
            distance - 0.5 * a * np.maximum(total - ts, 0.0) ** 2,
        ),
    )
    return np.asarray(np.clip(s / distance, 0.0, 1.0), dtype=np.float64)


class Controller:
    """The controller core (see the module docstring).

    Args:
        plant: what it drives.
        version: the advertised software version ``(major, minor)``; sets the control period (CB3 3.x: 8 ms,
            e-Series 5.x: 2 ms) and the frame layout.
        unlock_delay: seconds after a protective stop before ``unlock protective stop`` is accepted.
        powered: start powered on with brakes released (RUNNING); else start in POWER_OFF.
        spin_s: the control clock sleeps until this long before each deadline, then spins.
        realtime_priority: SCHED_FIFO priority for the control clock thread (programs run one below;
            None: normal scheduling). A real controller is a real-time system; give the emulator a priority
            above the client's when measuring the client's timing on a loaded machine.
        allowed_hosts: hosts that programs may ``socket_open`` (None: any).
        lockstep: run the lock-step clock (see the module docstring) instead of the real-time one.
        lockstep_timeout: in lock-step mode, the longest wall-clock wait for the program, s.
    """

    def __init__(
        self,
        plant: EmulatorPlant,
        *,
        version: tuple[int, int] = (3, 14),
        unlock_delay: float = 5.0,
        powered: bool = True,
        spin_s: float = 0.0003,
        allowed_hosts: frozenset[str] | None = None,
        realtime_priority: int | None = None,
        lockstep: bool = False,
        lockstep_timeout: float = 1.0,
    ) -> None:
        if version[0] not in (3, 5):
            raise ValueError(f"version: expected a CB3 (3.x) or e-Series (5.x) version, got {version}")
        expected_frame_length(version)  # fails early for a version without a realtime layout
        self.plant = plant
        self.version = version
        self.period = CB3_PERIOD if version[0] == 3 else E_SERIES_PERIOD
        self.unlock_delay = float(unlock_delay)
        self.spin_s = float(spin_s)
        self.realtime_priority = realtime_priority
        self.allowed_hosts = allowed_hosts
        if not lockstep_timeout > 0:
            raise ValueError(f"lockstep_timeout: expected > 0 s, got {lockstep_timeout}")
        self.lockstep = bool(lockstep)
        self.lockstep_timeout = float(lockstep_timeout)
        # lock-step bookkeeping: thread id → the cycle its clock wait needs (a wait for a later cycle than
        # the current one means the thread is ready for the next cycle); whether the program streams
        self._waiting: dict[int, int] = {}
        self._streaming = False
        self._catch_up = 0  # servoj calls that return at once: the program is that many cycles behind
        #: lock-step: also wait (up to ``gate_timeout`` s) until this returns True before a streaming cycle
        self.lockstep_gate: Callable[[], bool] | None = None
        self.gate_timeout = 2.0
        #: lock-step: while this returns True the motion and the plant stand still (see the module docstring)
        self.lockstep_pause: Callable[[], bool] | None = None
        self._cond = threading.Condition(threading.RLock())
        self._stats = ControllerStats()
        self.io = ControllerIO()  # registers, digital/analog outputs, speed slider (RTDE and URScript)
        # the active TCP (set_tcp) relative to the plant's own TCP (the twin's tool, DEFAULT_TCP_OFFSET_Z)
        self._tcp_delta = np.eye(4)
        self.robot_mode = RobotMode.RUNNING if powered else RobotMode.POWER_OFF
        self.safety_mode = SafetyMode.NORMAL
        self.program_state = ProgramState.STOPPED
        self.program_name = ""
        self.protective_stop_time = 0.0
        self.protective_stop_reason = ""
        with plant.lock:
            q = plant.joint_positions()
        self._q_cmd = q.copy()
        self._qd_cmd = np.zeros(6)
        self._qdd_cmd = np.zeros(6)
        self._motion: _Motion = _Hold(q.copy())
        self._cycle = 0
        self._t0 = time.monotonic()
        self._sample: frames.RealtimeSample | None = None
        self.frame_listeners: list[Callable[[bytes], None]] = []
        self.state_listeners: list[Callable[[bytes], None]] = []
        self.text_listeners: list[Callable[[bytes], None]] = []
        self.messages: collections.deque[str] = collections.deque(maxlen=200)
        self._program: tuple[Interpreter, threading.Thread, threading.Event] | None = None
        self._secondary: list[tuple[Interpreter, threading.Thread, threading.Event]] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._state_every = max(1, round(0.1 / self.period))

    # ---- lifecycle ----------------------------------------------------------------------------------------
    def start(self) -> None:
        """Start the control clock."""
        if self._thread is not None:
            raise RuntimeError("controller already started")
        self._t0 = time.monotonic()
        self._thread = threading.Thread(target=self._clock, name="ur-emulator-clock", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop programs (and wait for their threads, so none logs after the emulator is gone) and the
        clock. Safe to call twice."""
        with self._cond:
            programs = ([self._program] if self._program is not None else []) + list(self._secondary)
        self.stop_program("emulator shutting down")
        for interp, _, halt in programs:
            halt.set()
            interp.close_sockets()
        for _, thread, _ in programs:
            if thread is not threading.current_thread():
                thread.join(timeout=2.0)
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    # ---- clock --------------------------------------------------------------------------------------------
    def _clock(self) -> None:
        if self.realtime_priority is not None:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.realtime_priority))
            except (OSError, AttributeError) as exc:
                logger.warning("ur emulator: SCHED_FIFO %d refused (%s)", self.realtime_priority, exc)
        deadline = time.monotonic() + self.period
        last_sent = -math.inf
        while not self._stop.is_set():
            if not (self.lockstep and self._wait_program()):
                now = time.monotonic()
                if deadline - now > self.spin_s:
                    time.sleep(deadline - now - self.spin_s)
                while time.monotonic() < deadline:
                    pass
            try:
                frame, state_msg = self._cycle_once()
            except Exception:  # keep the clock alive; a plant failure must not kill the controller silently
                logger.exception("ur emulator: control cycle failed")
                frame, state_msg = b"", None
            for fn in list(self.frame_listeners):
                fn(frame)
            sent = time.monotonic()
            if not self.lockstep and sent - last_sent < 0.5 * self.period:
                # a late cycle's frame and the next one went out together: a client sees them as one
                # wake-up with two frames (a "host missed" period that is the emulator's, not the client's)
                self._stats.close_frames += 1
            last_sent = sent
            if state_msg is not None:
                for fn in list(self.state_listeners):
                    fn(state_msg)
            deadline += self.period
            now = time.monotonic()
            if self.lockstep and self._streaming:
                deadline = now + self.period  # lock-step cycles do not run behind the wall clock
            elif now > deadline + self.period:
                skipped = math.floor((now - deadline) / self.period)
                self._stats.overruns += skipped
                deadline += skipped * self.period

    def _program_ready(self) -> bool:
        """The primary program waits on the clock for a cycle still to come (lock held)."""
        prog = self._program
        if prog is None:
            return False
        need = self._waiting.get(prog[1].ident or -1)
        return need is not None and need > self._cycle

    def _wait_program(self) -> bool:
        """Lock-step: wait until the streaming program waits on the clock; False when it does not stream
        (the caller then paces the cycle by the wall clock)."""
        limit = time.monotonic() + self.lockstep_timeout
        with self._cond:
            while not self._stop.is_set():
                if self._program is None or not self._streaming:
                    return False
                if self._program_ready():
                    break
                remaining = limit - time.monotonic()
                if remaining <= 0:
                    self._stats.lockstep_timeouts += 1
                    logger.debug(
                        "ur emulator: lock-step: the program did not wait on the clock within %g s",
                        self.lockstep_timeout,
                    )
                    return True
                self._cond.wait(timeout=min(remaining, 0.05))
            gate = self.lockstep_gate
            if gate is not None:
                limit = time.monotonic() + self.gate_timeout
                while not self._stop.is_set() and not gate():
                    remaining = limit - time.monotonic()
                    if remaining <= 0:
                        # a frozen twin's cycle changes nothing the host sees but the controller time
                        pause = self.lockstep_pause
                        if pause is not None and pause():
                            self._stats.lockstep_idle_timeouts += 1
                        else:
                            self._stats.lockstep_timeouts += 1
                        logger.debug(
                            "ur emulator: lock-step: the host gate stayed shut for %g s", self.gate_timeout
                        )
                        break
                    self._cond.wait(timeout=min(remaining, 0.005))
        return True

    def wake(self) -> None:
        """Wake the lock-step clock (a host whose :attr:`lockstep_gate` may have opened calls this)."""
        with self._cond:
            self._cond.notify_all()

    def now(self) -> float:
        """Controller time, s since the clock started: cycles × period in lock-step mode, else wall time."""
        if self.lockstep:
            return self._cycle * self.period
        return time.monotonic() - self._t0

    def _cycle_once(self) -> tuple[bytes, bytes | None]:
        pause = self.lockstep_pause if self.lockstep else None
        if pause is not None and pause():
            return self._paused_cycle()
        with self._cond:
            q_new, qd_new, qdd_new = self._advance()
            lo, hi = self.plant.lower, self.plant.upper
            vmax = self.plant.velocity_limits
            if not (
                np.all(np.isfinite(q_new)) and np.all(np.isfinite(qd_new)) and np.all(np.isfinite(qdd_new))
            ):
                # never reached through the motion calls (they refuse non-finite input); a last guard so
                # the plant never sees NaN
                self._protective_stop("commanded joint state is not finite")
                q_new, qd_new, qdd_new = self._q_cmd.copy(), np.zeros(6), np.zeros(6)
            elif np.any(q_new < lo - 1e-9) or np.any(q_new > hi + 1e-9):
                j = int(np.nonzero((q_new < lo - 1e-9) | (q_new > hi + 1e-9))[0][0])
                self._protective_stop(f"joint {j} position {q_new[j]:.4f} rad outside its limits")
                q_new, qd_new, qdd_new = self._q_cmd.copy(), np.zeros(6), np.zeros(6)
            elif np.any(np.abs(qd_new) > vmax * SPEED_TOLERANCE):
                j = int(np.argmax(np.abs(qd_new) / vmax))
                self._protective_stop(f"joint {j} speed {qd_new[j]:.3f} rad/s over its limit {vmax[j]:.3f}")
                q_new, qd_new, qdd_new = self._q_cmd.copy(), np.zeros(6), np.zeros(6)
            with self.plant.lock:
                self.plant.command(q_new, qd_new)
                self.plant.step(self.period)
                q_act = self.plant.joint_positions()
                qd_act = self.plant.joint_velocities()
                pose = self.plant.tcp_pose()
                twist = self.plant.tcp_velocity()
                t_target = self.plant.fk(q_new) @ self._tcp_delta
            self._q_cmd, self._qd_cmd, self._qdd_cmd = q_new, qd_new, qdd_new
            self._cycle += 1
            self._stats.cycles += 1
            self._cond.notify_all()
            t_tool = quat_to_matrix(pose[3:])
            offset = t_tool @ self._tcp_delta[:3, 3]
            tool = np.concatenate(
                [pose[:3] + offset, quat_to_rotvec(matrix_to_quat(t_tool @ self._tcp_delta[:3, :3]))]
            )
            twist = np.concatenate([twist[:3] + np.cross(twist[3:], offset), twist[3:]])
            now = time.monotonic()
            sample = frames.RealtimeSample(
                time=self.now(),
                q_target=q_new,
                qd_target=qd_new,
                qdd_target=qdd_new,
                q_actual=q_act,
                qd_actual=qd_act,
                tool_vector_actual=tool,
                tcp_speed_actual=twist,
                tool_vector_target=matrix_to_pose6(t_target),
                robot_mode=int(self.robot_mode),
                safety_mode=int(self.safety_mode),
                program_state=int(self.program_state),
                joint_mode=253 if self.robot_mode == RobotMode.RUNNING else 236,
                send_time=now,
            )
            self._sample = sample
            frame = frames.build_realtime_frame(sample, self.version)
            state_msg = self._state_message(sample) if self._cycle % self._state_every == 0 else None
        return frame, state_msg

    def _paused_cycle(self) -> tuple[bytes, bytes | None]:
        """A lock-step cycle of a frozen twin: the last frame again, with the controller time advanced."""
        with self._cond:
            self._cycle += 1
            self._stats.cycles += 1
            self._cond.notify_all()
            last = self._sample
            if last is None:
                raise RuntimeError("lock-step pause before the first cycle")
            now = time.monotonic()
            sample = dataclasses.replace(last, time=self.now(), send_time=now)
            self._sample = sample
            frame = frames.build_realtime_frame(sample, self.version)
            state_msg = self._state_message(sample) if self._cycle % self._state_every == 0 else None
        return frame, state_msg

    def _state_message(self, s: frames.RealtimeSample) -> bytes:
        return frames.build_robot_state_message(
            version=self.version,
            timestamp_us=int(s.time * 1e6),
            power_on=self.robot_mode >= RobotMode.POWER_ON,
            protective_stopped=self.safety_mode == SafetyMode.PROTECTIVE_STOP,
            emergency_stopped=False,
            program_running=self.program_state == ProgramState.PLAYING,
            robot_mode=int(self.robot_mode),
            speed_scaling=1.0,
            q_actual=s.q_actual,
            q_target=s.q_target,
            qd_actual=s.qd_actual,
            tcp_pose=s.tool_vector_actual,
            tcp_offset=np.zeros(6),
            dh=self.plant.dh,
        )

    def _advance(self) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """Next commanded (q, qd, qdd) from the active motion. Called with the lock held."""
        m = self._motion
        dt = self.period
        q, qd = self._q_cmd.copy(), self._qd_cmd.copy()
        vmax = self.plant.velocity_limits
        if self.robot_mode != RobotMode.RUNNING and not isinstance(m, _Hold):
            m = self._motion = _Hold(q.copy())
        scale = self.io.speed_fraction()  # the speed slider slows every motion down (stops excepted)
        if isinstance(m, _Servo):
            self._stats.servo_cycles += 1
            n_sub = max(1, math.ceil(dt / 0.002 - 1e-9))
            h = dt / n_sub
            qdd = np.zeros(6)
            for _ in range(n_sub):
                m.elapsed += h * scale
                frac = min(1.0, m.elapsed / m.t)
                ref = m.prev + (m.target - m.prev) * frac
                vref = (m.target - m.prev) / m.t if m.elapsed < m.t + 1e-12 else np.zeros(6)
                qdd = m.gain * (ref - q) - m.gain * m.lookahead * (qd - vref)
                qd = np.clip(qd + qdd * h, -vmax, vmax)  # the servo never commands more than the limit
                q = q + qd * h
            return q, qd, qdd
        if isinstance(m, _Speed):
            target = m.qd * scale if self._cycle < m.until_cycle else np.zeros(6)
            step = m.a * dt
            qd_new = qd + np.clip(target - qd, -step, step)
            q_new = q + 0.5 * (qd + qd_new) * dt
            if self._cycle >= m.until_cycle and np.all(np.abs(qd_new) < 1e-9):
                self._motion = _Hold(q_new.copy())
            return q_new, qd_new, (qd_new - qd) / dt
        if isinstance(m, _Stop):
            stop_step = m.a * dt
            qd_new = qd - np.clip(qd, -stop_step, stop_step)
            q_new = q + 0.5 * (qd + qd_new) * dt
            if np.all(np.abs(qd_new) < 1e-12):
                with self.plant.lock:  # at rest: hold where the arm is
                    q_act = np.clip(self.plant.joint_positions(), self.plant.lower, self.plant.upper)
                self._motion = _Hold(q_act.copy())
                return q_act, np.zeros(6), np.zeros(6)
            return q_new, qd_new, (qd_new - qd) / dt
        if isinstance(m, _Traj):
            m.pos = min(m.pos + scale, float(len(m.samples)))
            k = m.pos - 1.0  # fractional sample index; -1 is the start
            i0 = math.floor(k)
            a = m.start if i0 < 0 else m.samples[i0]
            b = m.samples[min(i0 + 1, len(m.samples) - 1)]
            nxt = a + (b - a) * (k - i0)
            qd_new = (nxt - q) / dt
            if m.pos >= len(m.samples):
                self._motion = _Hold(nxt.copy())
                qd_new = np.zeros(6)
            return nxt.copy(), qd_new, (qd_new - qd) / dt
        if isinstance(m, _Freedrive):
            if m.guide is None:
                return q, np.zeros(6), np.zeros(6)
            guide_step = 0.5 * vmax * dt
            q_new = q + np.clip(m.guide - q, -guide_step, guide_step)
            return q_new, (q_new - q) / dt, np.zeros(6)
        # hold
        return m.q.copy(), np.zeros(6), np.zeros(6)

    # ---- safety -------------------------------------------------------------------------------------------
    def _protective_stop(self, reason: str, *, by_setpoint: bool = True) -> None:
        """Enter a protective stop (lock held): brake, stop the program, report. ``by_setpoint``: caused by
        what the host commanded (counted apart from stops raised from outside)."""
        if self.safety_mode == SafetyMode.PROTECTIVE_STOP:
            return
        self.safety_mode = SafetyMode.PROTECTIVE_STOP
        self.protective_stop_time = time.monotonic()
        self.protective_stop_reason = reason
        self._stats.protective_stops += 1
        self._stats.protective_stops_by_setpoints += int(by_setpoint)
        self._stats.protective_stop_reasons = (*self._stats.protective_stop_reasons[-49:], reason)
        self._motion = _Stop(PROTECTIVE_STOP_DECEL)
        logger.warning("ur emulator: protective stop: %s", reason)
        self._emit_text(f"C153: Protective stop: {reason}")
        self._halt_program_async()

    def trigger_protective_stop(self, reason: str) -> None:
        """Raise a protective stop from outside (tests, a simulated collision)."""
        with self._cond:
            self._protective_stop(reason, by_setpoint=False)

    def unlock_protective_stop(self) -> str:
        """Dashboard ``unlock protective stop``: the reply line."""
        with self._cond:
            if self.safety_mode != SafetyMode.PROTECTIVE_STOP:
                return "Protective stop releasing"
            if time.monotonic() - self.protective_stop_time < self.unlock_delay:
                return (
                    f"Cannot unlock protective stop until {self.unlock_delay:g}s after occurrence. "
                    "Always inspect cause of protective stop before unlocking"
                )
            self.safety_mode = SafetyMode.NORMAL
            self._motion = _Hold(self._q_cmd.copy())
            self._emit_text("Protective stop released")
            return "Protective stop releasing"

    def clear_safety_for_restart(self) -> None:
        """Dashboard ``restart safety``: the safety mode returns to NORMAL (the arm stays powered off)."""
        with self._cond:
            if self.safety_mode != SafetyMode.NORMAL:
                self.safety_mode = SafetyMode.NORMAL
                self._motion = _Hold(self._q_cmd.copy())
                self._emit_text("Safety system restarted")

    # ---- power (dashboard) --------------------------------------------------------------------------------
    def power_on(self) -> None:
        with self._cond:
            if self.robot_mode in (RobotMode.POWER_OFF, RobotMode.POWER_ON, RobotMode.IDLE):
                self.robot_mode = RobotMode.IDLE

    def power_off(self) -> None:
        with self._cond:
            self.robot_mode = RobotMode.POWER_OFF
            self._motion = _Hold(self._q_cmd.copy())
            self._qd_cmd = np.zeros(6)
        self.stop_program("power off")

    def brake_release(self) -> None:
        with self._cond:
            if self.robot_mode in (RobotMode.IDLE, RobotMode.POWER_ON, RobotMode.RUNNING):
                self.robot_mode = RobotMode.RUNNING

    # ---- programs -----------------------------------------------------------------------------------------
    def _emit_text(self, text: str) -> None:
        self.messages.append(text)
        msg = frames.build_text_message(text, timestamp=int(self.now() * 1e6))
        for fn in list(self.text_listeners):
            fn(msg)

    def submit_script(self, source: str) -> None:
        """A program received on 30001/30002/30003: parse it and run it (a ``def`` replaces the running
        one).
        """
        text = source if source.lstrip().startswith(("def ", "sec ")) else _wrap_snippet(source)
        try:
            program = parse_program(text)
        except ScriptSyntaxError as exc:
            logger.warning("ur emulator: program rejected: %s", exc)
            self._emit_text(f"Syntax error: {exc}")
            return
        if program.kind == "sec":
            self._start(program, secondary=True)
            return
        with self._cond:
            refused = ""
            if self.robot_mode != RobotMode.RUNNING:
                refused = f"robot mode is {self.robot_mode.name}"
            elif self.safety_mode != SafetyMode.NORMAL:
                refused = f"safety mode is {self.safety_mode.name}"
        if refused:
            self._emit_text(f"Program {program.name} not started: {refused}")
            return
        self.stop_program(f"replaced by program {program.name}")
        self._start(program, secondary=False)

    def _start(self, program: Program, *, secondary: bool) -> None:
        halt = threading.Event()
        host: _Host = _SecondaryHost(self) if secondary else _Host(self)
        host.bind(halt)
        interp = Interpreter(program, host, halt, allowed_hosts=self.allowed_hosts)
        thread = threading.Thread(
            target=self._run_program,
            args=(interp, halt, secondary),
            name=f"urscript-{program.name}",
            daemon=True,
        )
        with self._cond:
            if secondary:
                self._secondary = [s for s in self._secondary if s[1].is_alive()]
                self._secondary.append((interp, thread, halt))
            else:
                self._program = (interp, thread, halt)
                self._streaming = False
                self.program_name = program.name
                self.program_state = ProgramState.PLAYING
                self._stats.programs_started += 1
        thread.start()

    def _run_program(self, interp: Interpreter, halt: threading.Event, secondary: bool) -> None:
        name = interp.program.name
        if self.realtime_priority is not None and not secondary:
            # the program runs in the controller's real-time domain too (just below the clock)
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(max(1, self.realtime_priority - 1)))
            except (OSError, AttributeError) as exc:
                logger.warning("ur emulator: SCHED_FIFO for program %s refused (%s)", name, exc)
        try:
            interp.run()
            outcome = "finished"
        except ProgramHalted:
            outcome = "halted"
        except ScriptRuntimeError as exc:
            outcome = "runtime error"
            logger.warning("ur emulator: runtime exception in program %s: %s", name, exc)
            self._emit_text(f"Runtime exception in {name}: {exc}")
        except Exception as exc:  # a bug in the interpreter must still stop the program cleanly
            logger.exception("ur emulator: program %s crashed", name)
            outcome = "runtime error"
            self._emit_text(f"Runtime exception in {name}: {exc}")
        finally:
            interp.close_sockets()
        if secondary:
            return
        with self._cond:
            if self._program is not None and self._program[0] is interp:
                self._program = None
                self._streaming = False
                self.program_state = ProgramState.STOPPED
                if isinstance(self._motion, _Servo | _Speed | _Traj | _Freedrive):
                    self._motion = _Stop(PROGRAM_END_DECEL)
                self._cond.notify_all()
        logger.info("ur emulator: program %s %s", name, outcome)

    def _halt_program_async(self) -> None:
        prog = self._program
        if prog is not None:
            prog[2].set()
            prog[0].close_sockets()

    def stop_program(self, reason: str) -> bool:
        """Halt the running program and wait for it to end; True if one was running."""
        with self._cond:
            prog = self._program
            secondaries = list(self._secondary) if reason == "emulator shutting down" else []
        for p in [*secondaries, *([prog] if prog else [])]:
            p[2].set()
            p[0].close_sockets()
            with self._cond:
                self._cond.notify_all()
            if p[1] is not threading.current_thread():
                p[1].join(timeout=2.0)
        if prog is not None:
            logger.info("ur emulator: program %s stopped (%s)", prog[0].program.name, reason)
        return prog is not None

    # ---- state for servers/tests --------------------------------------------------------------------------
    @property
    def running_program(self) -> str | None:
        """Name of the running program, or None."""
        prog = self._program
        return prog[0].program.name if prog is not None else None

    def stats(self) -> ControllerStats:
        """A copy of the counters."""
        with self._cond:
            return dataclasses.replace(self._stats)

    def reset_stats(self) -> None:
        """Zero the counters (e.g. after a warm-up)."""
        with self._cond:
            self._stats = ControllerStats()

    def joint_positions(self) -> NDArray[np.float64]:
        """The plant's measured joints (thread-safe)."""
        with self.plant.lock:
            return self.plant.joint_positions()

    def last_sample(self) -> frames.RealtimeSample | None:
        """What the last realtime frame reported."""
        return self._sample

    def guide(self, q: NDArray[np.float64]) -> None:
        """Move the arm by hand in freedrive (an operator pushing it): it follows ``q`` at half speed.

        Raises:
            RuntimeError: freedrive is not active (a real arm would hold position).
            ValueError: ``q`` is not 6 finite values within the joint limits.
        """
        arr = np.asarray(q, dtype=np.float64)
        if arr.shape != (6,) or not np.all(np.isfinite(arr)):
            raise ValueError(f"guide: expected 6 finite joint positions, got {arr.tolist()}")
        if np.any(arr < self.plant.lower) or np.any(arr > self.plant.upper):
            raise ValueError(f"guide: joints {arr.tolist()} are outside the limits")
        with self._cond:
            if not isinstance(self._motion, _Freedrive):
                raise RuntimeError("guide: the arm is not in freedrive (the control program must enable it)")
            self._motion.guide = arr

    @property
    def in_freedrive(self) -> bool:
        """Freedrive is active."""
        return isinstance(self._motion, _Freedrive)

    # ---- what programs call (through _Host) ---------------------------------------------------------------
    def _wait_cycles(self, n: int, halt: threading.Event, until: Callable[[], bool] | None = None) -> None:
        tid = threading.get_ident()
        with self._cond:
            target = self._cycle + n
            prog = self._program
            if prog is not None and prog[1].ident == tid:
                self._streaming = True
            try:
                while not halt.is_set():
                    if (until is not None and until()) or (until is None and self._cycle >= target):
                        return
                    if self.lockstep and self._waiting.get(tid) != self._cycle + 1:
                        # ready for the next cycle: wake the lock-step clock (once per cycle, not per wake-up)
                        self._waiting[tid] = self._cycle + 1
                        self._cond.notify_all()
                    self._cond.wait(timeout=0.05)
            finally:
                self._waiting.pop(tid, None)
        raise ProgramHalted

    def _check_can_move(self, what: str) -> None:
        if self.robot_mode != RobotMode.RUNNING:
            raise ScriptRuntimeError(f"{what}: the robot is not running (mode {self.robot_mode.name})")
        if self.safety_mode != SafetyMode.NORMAL:
            raise ProgramHalted

    def _check_finite(self, what: str, **values: float | list[float] | NDArray[np.float64] | None) -> bool:
        """Protective stop (lock held) if any value of a motion command is NaN or infinite (NaN compares
        false, so it would pass every limit check); False then."""
        for name, value in values.items():
            if value is None:
                continue
            arr = np.asarray(value, dtype=np.float64).reshape(-1)
            bad = np.nonzero(~np.isfinite(arr))[0]
            if bad.size:
                where = f"{name}[{int(bad[0])}]" if arr.size > 1 else name
                self._protective_stop(f"{what}: {where} = {float(arr[bad[0]])} is not a finite number")
                return False
        return True

    def _check_limits(self, q: NDArray[np.float64], what: str) -> bool:
        lo, hi = self.plant.lower, self.plant.upper
        bad = np.nonzero((q < lo) | (q > hi))[0]
        if bad.size:
            j = int(bad[0])
            self._protective_stop(
                f"{what}: joint {j} target {q[j]:.4f} rad outside [{lo[j]:.4f}, {hi[j]:.4f}]"
            )
            return False
        return True

    def servoj(self, q: list[float], t: float, lookahead: float, gain: float, halt: threading.Event) -> None:
        target = np.asarray(q, dtype=np.float64)
        with self._cond:
            self._check_can_move("servoj")
            if not self._check_finite("servoj", q=target, t=t, lookahead_time=lookahead, gain=gain):
                raise ProgramHalted
            self._stats.servoj_calls += 1
            m = self._motion
            prev = m.target if isinstance(m, _Servo) else self._q_cmd.copy()
            if not self._check_limits(target, "servoj"):
                raise ProgramHalted
            # the step from the previous target over the time since that target was set, never less than t:
            # a program that repeats a target for a few cycles and then moves on (ur_rtde's servo thread when
            # setpoints come slower than the control rate), or one that the loaded host delayed, is not
            # commanding a faster motion
            now = self.now()
            changed = not isinstance(m, _Servo) or bool(np.any(target != m.target))
            since = now - m.changed_at if isinstance(m, _Servo) else 0.0
            implied = np.abs(target - prev) / max(t, since)
            vmax = self.plant.velocity_limits
            self._record_implied(implied, vmax)
            if np.any(implied > vmax * SPEED_TOLERANCE):
                j = int(np.argmax(implied / vmax))
                self._protective_stop(
                    f"servoj setpoint implies joint {j} speed {implied[j]:.3f} rad/s "
                    f"over its limit {vmax[j]:.3f} (a step of {target[j] - prev[j]:+.4f} rad in "
                    f"{max(t, since):.3f} s)"
                )
                raise ProgramHalted
            if isinstance(m, _Servo):
                # continue from where the reference is now, so a late setpoint does not jump
                frac = min(1.0, m.elapsed / m.t)
                start = m.prev + (m.target - m.prev) * frac
                # the previous call covered m.cycles cycles; every cycle after that without a call was missed
                gap = self._cycle - (m.registered_cycle + m.cycles)
                if gap > 0:
                    self._stats.missed_servo_cycles += gap
                    self._catch_up = min(gap, MAX_CATCH_UP)
            else:
                start = prev
            n = max(1, round(t / self.period))
            changed_at = now if changed or not isinstance(m, _Servo) else m.changed_at
            self._motion = _Servo(
                start,
                target,
                t,
                lookahead,
                gain,
                registered_cycle=self._cycle,
                cycles=n,
                changed_at=changed_at,
            )
            if self._catch_up > 0 and not self.lockstep:
                # the program fell behind: the messages the host sent meanwhile are queued, and a controller
                # that never misses would have run them already; this call does not wait for a cycle
                self._catch_up -= 1
                return
        self._wait_cycles(n, halt)

    def speedj(self, qd: list[float], a: float, t: float | None, halt: threading.Event) -> None:
        vel = np.asarray(qd, dtype=np.float64)
        with self._cond:
            self._check_can_move("speedj")
            if not self._check_finite("speedj", qd=vel, a=a, t=t):
                raise ProgramHalted
            n = max(1, round((t if t is not None else self.period) / self.period))
            vmax = self.plant.velocity_limits
            self._record_implied(np.abs(vel), vmax)
            if np.any(np.abs(vel) > vmax * SPEED_TOLERANCE):
                j = int(np.argmax(np.abs(vel) / vmax))
                self._protective_stop(
                    f"speedj: joint {j} speed {vel[j]:.3f} rad/s over its limit {vmax[j]:.3f}"
                )
                raise ProgramHalted
            self._motion = _Speed(vel, a, self._cycle + n + 1)
        self._wait_cycles(n, halt)

    def _record_implied(self, speed: NDArray[np.float64], vmax: NDArray[np.float64]) -> None:
        """Keep the largest joint speed a setpoint implied (lock held)."""
        st = self._stats
        st.max_implied_joint_speed = max(st.max_implied_joint_speed, float(np.max(speed)))
        st.max_implied_speed_ratio = max(st.max_implied_speed_ratio, float(np.max(speed / vmax)))

    def stopj(self, a: float, halt: threading.Event) -> None:
        with self._cond:
            if not self._check_finite("stopj", a=a):
                raise ProgramHalted
            if not isinstance(self._motion, _Hold):
                self._motion = _Stop(a)
        self._wait_cycles(0, halt, until=lambda: isinstance(self._motion, _Hold))

    def movej(self, q: list[float], a: float, v: float, t: float, halt: threading.Event) -> None:
        target = np.asarray(q, dtype=np.float64)
        with self._cond:
            self._check_can_move("movej")
            if not self._check_finite("movej", q=target, a=a, v=v, t=t):
                raise ProgramHalted
            if not self._check_limits(target, "movej"):
                raise ProgramHalted
            start = self._q_cmd.copy()
            delta = target - start
            dist = float(np.max(np.abs(delta)))
            if dist < 1e-9:
                return
            vmax = self.plant.velocity_limits
            ratio = np.abs(delta) / dist
            v_cap = float(np.min(np.where(ratio > 1e-9, vmax / np.maximum(ratio, 1e-9), np.inf)))
            s = _trapezoid(dist, min(v, v_cap), a, self.period, t)
            self._motion = _Traj(start[None, :] + s[:, None] * delta[None, :], start.copy())
        self._wait_cycles(0, halt, until=lambda: not isinstance(self._motion, _Traj))

    def movel(self, pose: list[float], a: float, v: float, t: float, halt: threading.Event) -> None:
        with self._cond:
            self._check_can_move("movel")
            if not self._check_finite("movel", pose=pose, a=a, v=v, t=t):
                raise ProgramHalted
            start_q = self._q_cmd.copy()
        inv_delta = np.linalg.inv(self._tcp_delta)
        t0 = self.plant.fk(start_q)
        t1 = pose6_to_matrix(np.asarray(pose, dtype=np.float64)) @ inv_delta
        dp = t1[:3, 3] - t0[:3, 3]
        r0 = t0[:3, :3]
        w = quat_to_rotvec(matrix_to_quat(r0.T @ t1[:3, :3]))
        dist = float(np.linalg.norm(dp))
        s = _trapezoid(dist if dist > 1e-6 else float(np.linalg.norm(w)), v, a, self.period, t)
        samples = np.empty((len(s), 6))
        q_prev = start_q
        for i, si in enumerate(s):
            ti = np.eye(4)
            ti[:3, :3] = r0 @ quat_to_matrix(rotvec_to_quat(w * si))
            ti[:3, 3] = t0[:3, 3] + dp * si
            qi = self.plant.ik(ti, q_prev)
            if qi is None:
                raise ScriptRuntimeError(
                    f"movel: no inverse kinematics solution at {100 * si:.0f}% of the path"
                )
            samples[i] = qi
            q_prev = qi
        steps = np.abs(np.diff(np.vstack([start_q, samples]), axis=0)) / self.period
        if np.any(steps > self.plant.velocity_limits):
            raise ScriptRuntimeError(
                "movel: the path needs joint speeds over the limits (near a singularity?)"
            )
        with self._cond:
            self._check_can_move("movel")
            self._motion = _Traj(samples, start_q.copy())
        self._wait_cycles(0, halt, until=lambda: not isinstance(self._motion, _Traj))

    def freedrive(self, on: bool, halt: threading.Event) -> None:
        with self._cond:
            if on:
                self._check_can_move("freedrive_mode")
                if not isinstance(self._motion, _Freedrive):
                    self._motion = _Freedrive()
                    self._emit_text("Freedrive mode on")
            elif isinstance(self._motion, _Freedrive):
                self._motion = _Hold(self._q_cmd.copy())
                self._emit_text("Freedrive mode off")

    def actual_q(self) -> list[float]:
        with self.plant.lock:
            return [float(v) for v in self.plant.joint_positions()]

    def target_q(self) -> list[float]:
        with self._cond:
            return [float(v) for v in self._q_cmd]

    def actual_tcp_pose(self) -> list[float]:
        with self.plant.lock:
            pose = self.plant.tcp_pose()
        t = np.eye(4)
        t[:3, :3] = quat_to_matrix(pose[3:])
        t[:3, 3] = pose[:3]
        return [float(v) for v in matrix_to_pose6(t @ self._tcp_delta)]

    # ---- tool frame, kinematics and other services of the control program (ur_rtde's script) ---------------
    def set_tcp(self, pose: list[float]) -> None:
        """``set_tcp``: the active TCP as a pose relative to the tool flange."""
        t_default = np.eye(4)
        t_default[2, 3] = DEFAULT_TCP_OFFSET_Z
        with self._cond:
            self._tcp_delta = np.linalg.inv(t_default) @ pose6_to_matrix(np.asarray(pose, dtype=np.float64))

    def tcp_offset(self) -> list[float]:
        """``get_tcp_offset``: the active TCP relative to the flange."""
        t_default = np.eye(4)
        t_default[2, 3] = DEFAULT_TCP_OFFSET_Z
        return [float(v) for v in matrix_to_pose6(t_default @ self._tcp_delta)]

    def forward_kin(self, q: list[float]) -> list[float]:
        """The active TCP's pose at joints ``q``."""
        return [
            float(v)
            for v in matrix_to_pose6(self.plant.fk(np.asarray(q, dtype=np.float64)) @ self._tcp_delta)
        ]

    def inverse_kin(self, pose: list[float], q_near: list[float] | None) -> list[float] | None:
        """Joints that put the active TCP at ``pose``, closest to ``q_near`` (default: the current target)."""
        target = pose6_to_matrix(np.asarray(pose, dtype=np.float64)) @ np.linalg.inv(self._tcp_delta)
        near = self._q_cmd.copy() if q_near is None else np.asarray(q_near, dtype=np.float64)
        q = self.plant.ik(target, near)
        return None if q is None else [float(v) for v in q]

    def is_steady(self) -> bool:
        """The arm holds still: no motion is active and the measured joint speeds are ~0."""
        with self.plant.lock:
            qd = self.plant.joint_velocities()
        return isinstance(self._motion, _Hold) and bool(np.all(np.abs(qd) < 1e-3))

    def stopl(self, a: float, halt: threading.Event) -> None:
        """Decelerate the tool at ``a`` m/s² (each joint slows in proportion, so the path is kept)."""
        with self._cond:
            if isinstance(self._motion, _Hold):
                return
            v_tool = float(np.linalg.norm(self._tool_speed(self._q_cmd, self._qd_cmd)))
            t_stop = max(v_tool / a, self.period)
            self._motion = _Stop(np.maximum(np.abs(self._qd_cmd) / t_stop, 1e-6))
        self._wait_cycles(0, halt, until=lambda: isinstance(self._motion, _Hold))

    def _tool_speed(self, q: NDArray[np.float64], qd: NDArray[np.float64]) -> NDArray[np.float64]:
        h = 1e-6
        p0 = self.plant.fk(q)[:3, 3]
        return np.asarray((self.plant.fk(q + qd * h)[:3, 3] - p0) / h, dtype=np.float64)

    def speedl(self, xd: list[float], a: float, t: float | None, halt: threading.Event) -> None:
        """Tool speed ``xd`` (m/s, rad/s, base frame) as joint speeds through the Jacobian at the target.

        Raises ScriptRuntimeError near a singularity (the joint speeds would be unbounded).
        """
        with self._cond:
            q = self._q_cmd.copy()
        jac = self._jacobian(q)
        if np.linalg.cond(jac) > 1e6:
            raise ScriptRuntimeError("speedl: the arm is at a singularity")
        qd = np.linalg.solve(jac, np.asarray(xd, dtype=np.float64))
        v_tool = max(float(np.linalg.norm(xd[:3])), 1e-9)
        a_joint = a * float(np.max(np.abs(qd))) / v_tool if np.any(qd) else a
        self.speedj([float(v) for v in qd], max(a_joint, 1e-6), t, halt)

    def _jacobian(self, q: NDArray[np.float64]) -> NDArray[np.float64]:
        """``(6, 6)`` geometric Jacobian of the active TCP (linear; angular in the base frame), numerical."""
        h = 1e-6
        t0 = self.plant.fk(q) @ self._tcp_delta
        jac = np.zeros((6, 6))
        for j in range(6):
            dq = q.copy()
            dq[j] += h
            t1 = self.plant.fk(dq) @ self._tcp_delta
            jac[:3, j] = (t1[:3, 3] - t0[:3, 3]) / h
            jac[3:, j] = quat_to_rotvec(matrix_to_quat(t1[:3, :3] @ t0[:3, :3].T)) / h
        return jac

    def script_protective_stop(self) -> None:
        """``protective_stop()`` from a program."""
        with self._cond:
            self._protective_stop("protective_stop() called by the program")


def _wrap_snippet(source: str) -> str:
    """Bare script lines (no ``def``) run as a one-off program, as the controller does."""
    body = "\n".join("  " + line.strip() for line in source.splitlines() if line.strip())
    return f"def snippet():\n{body}\nend\n"


class _Host:
    """The :class:`~.urscript.MotionHost` that a program's interpreter sees."""

    def __init__(self, ctl: Controller) -> None:
        self.ctl = ctl
        self.period = ctl.period
        self.io = ctl.io
        self.read_timeout_floor = LOCKSTEP_READ_TIMEOUT_FLOOR if ctl.lockstep else 0.0
        self._halt_event = threading.Event()
        self._tls = threading.local()

    def _h(self) -> threading.Event:
        halt: threading.Event | None = getattr(self._tls, "halt", None)  # a URScript thread's own flag
        return self._halt_event if halt is None else halt

    def bind(self, halt: threading.Event) -> None:
        self._halt_event = halt

    def servoj(self, q: list[float], t: float, lookahead_time: float, gain: float) -> None:
        self.ctl.servoj(q, t, lookahead_time, gain, self._h())

    def speedj(self, qd: list[float], a: float, t: float | None) -> None:
        self.ctl.speedj(qd, a, t, self._h())

    def stopj(self, a: float) -> None:
        self.ctl.stopj(a, self._h())

    def movej(self, q: list[float], a: float, v: float, t: float) -> None:
        self.ctl.movej(q, a, v, t, self._h())

    def movel(self, pose: list[float], a: float, v: float, t: float) -> None:
        self.ctl.movel(pose, a, v, t, self._h())

    def wait_cycles(self, n: int) -> None:
        self.ctl._wait_cycles(n, self._h())

    def freedrive(self, on: bool) -> None:
        self.ctl.freedrive(on, self._h())

    def actual_q(self) -> list[float]:
        return self.ctl.actual_q()

    def target_q(self) -> list[float]:
        return self.ctl.target_q()

    def actual_tcp_pose(self) -> list[float]:
        return self.ctl.actual_tcp_pose()

    def textmsg(self, text: str) -> None:
        self.ctl._emit_text(text)

    def bind_thread_halt(self, halt: threading.Event) -> None:
        """Blocking calls from the calling (URScript) thread wake on ``halt`` (its ``kill`` flag)."""
        self._tls.halt = halt

    def stopl(self, a: float) -> None:
        self.ctl.stopl(a, self._h())

    def speedl(self, xd: list[float], a: float, t: float | None) -> None:
        self.ctl.speedl(xd, a, t, self._h())

    def forward_kin(self, q: list[float]) -> list[float]:
        return self.ctl.forward_kin(q)

    def inverse_kin(self, pose: list[float], q_near: list[float] | None) -> list[float] | None:
        return self.ctl.inverse_kin(pose, q_near)

    def set_tcp(self, pose: list[float]) -> None:
        self.ctl.set_tcp(pose)

    def tcp_offset(self) -> list[float]:
        return self.ctl.tcp_offset()

    def target_tcp_pose(self) -> list[float]:
        return self.ctl.forward_kin(self.ctl.target_q())

    def is_steady(self) -> bool:
        return self.ctl.is_steady()

    def protective_stop(self) -> None:
        self.ctl.script_protective_stop()

    def in_freedrive(self) -> bool:
        return self.ctl.in_freedrive

    def clock_cycles(self) -> int:
        return self.ctl._cycle


class _SecondaryHost(_Host):
    """Secondary (``sec``) programs may not move the arm."""

    def _no_motion(self, what: str) -> None:
        raise ScriptRuntimeError(f"{what} is not allowed in a secondary program")

    def servoj(self, q: list[float], t: float, lookahead_time: float, gain: float) -> None:
        self._no_motion("servoj")

    def speedj(self, qd: list[float], a: float, t: float | None) -> None:
        self._no_motion("speedj")

    def stopj(self, a: float) -> None:
        self._no_motion("stopj")

    def movej(self, q: list[float], a: float, v: float, t: float) -> None:
        self._no_motion("movej")

    def movel(self, pose: list[float], a: float, v: float, t: float) -> None:
        self._no_motion("movel")

    def freedrive(self, on: bool) -> None:
        self._no_motion("freedrive_mode")

    def stopl(self, a: float) -> None:
        self._no_motion("stopl")

    def speedl(self, xd: list[float], a: float, t: float | None) -> None:
        self._no_motion("speedl")
