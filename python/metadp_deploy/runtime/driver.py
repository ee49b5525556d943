"""The driver's servo loop: keypose targets in, joint setpoints out at the robot's rate (no Zenoh here).

:class:`DriverCore` owns the robot and the arm state machine (:mod:`metadp_deploy.runtime.arm_state`:
``DISCONNECTED → IDLE → MOVING → HOLDING → FAULT(kind) → RECOVERING → IDLE``). Its loop
(:meth:`DriverCore.run`, one thread, clocked by the robot's ``wait_state``) does, every control period:

1. read the state frame (the clock); a protective/emergency stop or a program that is no longer running in
   the frame is a ``FAULT``;
2. in ``FAULT`` / ``RECOVERING`` / with the e-stop latched: send nothing, drop the motion, publish the state;
3. if the watchdog has expired while moving: brake along the path to rest (jerk-limited), ``HOLDING``;
4. if a motion is active: send the joint path's sample at ``n · period`` (the path the safety check solved
   when the target was accepted; no IK in the loop), and on arrival command the gripper, wait for it, and
   report ``arrived``;
5. otherwise hold (send the last setpoint again).

Every setpoint goes through one function that checks the e-stop latch and the arm state under the command
lock that :meth:`DriverCore.engage_estop` also holds, so no setpoint follows an engaged latch. An exception in
the loop is a ``FAULT`` (``link_lost``, ``protective_stop``, ``program_ended``, ``driver_error``), never the
end of the loop. Leaving ``FAULT`` (and the non-watchdog ``HOLDING``) takes an explicit
:meth:`DriverCore.recover`.

:meth:`DriverCore.submit` (called from the node's receive thread) runs every safety check and plans the motion
before handing it to the loop, so an invalid target never reaches the robot; outside ``IDLE`` it refuses with
the arm state and its cause. Events are reported through the ``on_status`` callback (a :class:`MotionStatus`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from metadp_deploy.motion import ArmKinematics, JointPath, LinearTrajectory
from metadp_deploy.motion.joint_path import brake_along
from metadp_deploy.motion.rotations import quat_angle
from metadp_deploy.robots.base import (
    DeviceNotConnectedError,
    Robot,
    RobotCommandError,
    RobotFaultError,
    RobotState,
    StaleStateError,
)
from metadp_deploy.runtime.arm_state import ArmState, ArmStateMachine, ArmStatus
from metadp_deploy.runtime.messages import MotionStatus, MotionTarget
from metadp_deploy.runtime.safety import EStopLatch, SafetyConfig, TargetRefused, Watchdog, check_target

logger = logging.getLogger(__name__)

F64 = NDArray[np.float64]

__all__ = ["ArmNotReady", "DriverConfig", "DriverCore", "DriverStats"]


@dataclasses.dataclass(frozen=True)
class DriverConfig:
    """Driver settings.

    Attributes:
        safety: limits and watchdog.
        gripper_timeout: longest wait for the gripper after arrival, s.
        gripper_settle: the gripper counts as done when its width changed less than 0.5 mm over this long, s.
        pace_idle: sleep one period of wall-clock time per cycle while holding (for lock-step twins whose
            ``wait_state`` returns at once; a real robot paces itself).
        state_every: report the state every this many cycles.
        stale_limit: the loop ends when no state frame arrived for this long, s (shorter gaps are skipped).
        tracking_limit: hold when the measured TCP is farther than this from the commanded one during a
            motion, m (a collision or a blocked arm; the arm then holds where it is).
    """

    safety: SafetyConfig = dataclasses.field(default_factory=SafetyConfig)
    gripper_timeout: float = 1.5
    gripper_settle: float = 0.15
    pace_idle: bool = False
    state_every: int = 4
    stale_limit: float = 1.0
    tracking_limit: float = 0.05


@dataclasses.dataclass
class _Motion:
    """One motion of the loop.

    ``traj`` is the Cartesian plan and ``path`` its joints at the servo period (``path.times (n,)``,
    ``path.qs (n, dof)``), solved once by the safety check; the loop streams ``path``. A homing motion has a
    ruckig ``joint_traj`` instead.
    """

    target: MotionTarget
    traj: LinearTrajectory
    plan_time: float
    path: JointPath | None = None
    joint_traj: Any = None  # a ruckig Trajectory in joint space (homing), instead of ``traj``/``path``
    braking: bool = False
    cycle: int = 0
    t_start: float = 0.0
    phase: str = "arm"  # "arm" → "gripper" → done
    gripper_cycles: int = 0  # control cycles since the gripper command (the robot's clock)
    gripper_hist: list[tuple[float, float]] = dataclasses.field(default_factory=list)


@dataclasses.dataclass
class DriverStats:
    """Counters and timings of the loop.

    Attributes:
        cycles: control cycles run.
        accepted: targets accepted.
        refused: refused targets by reason.
        holds: watchdog holds.
        stale: late state frames (``wait_state`` timed out).
        cycle_times: recent per-cycle compute times (after ``wait_state`` returned), s.
        lateness: recent intervals between state frames minus the period, s.
    """

    cycles: int = 0
    accepted: int = 0
    refused: dict[str, int] = dataclasses.field(default_factory=dict)
    holds: int = 0
    stale: int = 0
    cycle_times: list[float] = dataclasses.field(default_factory=list)
    lateness: list[float] = dataclasses.field(default_factory=list)


class ArmNotReady(RuntimeError):
    """The arm cannot do what was asked in its current state (the message names the state and its cause)."""


class _NotSent(Exception):
    """A command was not sent: the e-stop latch or the arm state forbids it (checked under the command
    lock)."""


class DriverCore:
    """Safety checks, planning and the servo loop for one robot, with the arm state machine
    (:mod:`metadp_deploy.runtime.arm_state`).

    Args:
        robot: a connected robot.
        kinematics: its kinematics (base and tool transforms matching the reported TCP pose).
        config: driver settings.
        on_status: called with every :class:`MotionStatus` (from the loop or the submitting thread).
        on_state: called every ``state_every`` cycles with the state and the driver mode (and every 0.1 s
            with the last state while no frame arrives, so a fault is seen).
        robot_lock: held around every robot call (a twin shares PyBullet with the cameras).
    """

    def __init__(
        self,
        robot: Robot,
        kinematics: ArmKinematics,
        config: DriverConfig | None = None,
        *,
        on_status: Callable[[MotionStatus], None] | None = None,
        on_state: Callable[[RobotState, str], None] | None = None,
        robot_lock: Any = None,
    ) -> None:
        self.robot = robot
        self.kin = kinematics
        self.config = config or DriverConfig()
        self.on_status = on_status or (lambda _s: None)
        self.on_state = on_state or (lambda _s, _m: None)
        self._robot_lock = robot_lock if robot_lock is not None else contextlib.nullcontext()
        self.period = 1.0 / robot.control_rate_hz
        self.watchdog = Watchdog(self.config.safety.watched_roles, self.config.safety.watchdog_timeout)
        self.estop = EStopLatch()
        self.arm = ArmStateMachine()
        self.stats = DriverStats()
        self._lock = threading.Lock()
        # Held around every robot command together with the e-stop latch check (see _send), and by
        # engage_estop around latching + stopping: once the latch is set no command can follow it.
        self._cmd_lock = threading.RLock()
        self._pending: _Motion | None = None
        self._active: _Motion | None = None
        self._stop = threading.Event()
        self._q_cmd: F64 | None = None
        self._state: RobotState | None = None
        self._state_time = 0.0  # monotonic time the loop last stored a state
        self._resync_time = 0.0
        self._thread: threading.Thread | None = None
        self._max_samples = 20000

    # ---- inputs (any thread) ------------------------------------------------------------------------
    @property
    def mode(self) -> str:
        """``"estopped"`` while the e-stop latch is engaged, else the arm state's label (``"idle"``,
        ``"moving"``, ``"holding"``, ``"fault:<kind>"``, ``"recovering"``, ``"disconnected"``)."""
        if self.estop.engaged:
            return "estopped"
        return self.arm.status.label

    @property
    def loop_alive(self) -> bool:
        """The servo loop thread runs."""
        return self._thread is not None and self._thread.is_alive()

    @property
    def active_path(self) -> JointPath | None:
        """The joint path the loop streams now (``times (n,)`` s from the motion's start, ``qs (n, dof)``
        rad; after a watchdog stop, the braking path), or None without a straight-line motion."""
        with self._lock:
            motion = self._active
        return None if motion is None else motion.path

    def heartbeat(self, role: str) -> None:
        """A validated heartbeat of ``role`` arrived."""
        self.watchdog.beat(role)

    def engage_estop(self, reason: str) -> None:
        """Latch and stop now (``robot.stop()`` under the command lock, so no setpoint follows the latch);
        the arm goes to ``FAULT(estop)`` and targets are refused."""
        reason = reason or "emergency stop"
        with self._robot_lock, self._cmd_lock:
            self.estop.engage(reason)
            with self._lock:
                self._pending = None
            logger.warning("e-stop engaged: %s", reason)
            try:
                self.robot.stop()
            except Exception as exc:  # the link may be gone; the latch still holds every command
                logger.error("e-stop: robot.stop() failed: %s", exc)
            self._q_cmd = None
            self._fail_active(f"fault:estop: e-stop: {reason}", state="estopped")
        self.arm.fault("estop", f"e-stop: {reason}")

    def release_estop(self) -> None:
        """Release the latch. The arm stays in ``FAULT(estop)`` until :meth:`recover` is called."""
        self.estop.release()
        logger.warning("e-stop released (the arm stays stopped until an explicit recover())")
        self._emit(MotionStatus(target_id=-1, state="released"))

    def resync(self) -> None:
        """Forget the commanded joints (after the robot was moved externally, e.g. a twin reset); the next
        cycle holds the measured position. Call with the robot lock held or the loop idle."""
        with self._lock:
            self._active = None
            self._pending = None
            self._q_cmd = None
            self._state = None
            # a frame received before this call shows the arm before the external move: not used
            self._resync_time = time.monotonic()

    def recover(self, *, unlock: bool = False, timeout: float = 20.0) -> None:
        """Leave ``HOLDING`` or ``FAULT`` explicitly: ``RECOVERING`` → (``robot.recover(unlock=...)``: on a
        UR, unlock a protective stop only when ``unlock`` is set, then restart the control program from the
        measured joints) → ``IDLE``.

        Raises:
            ArmNotReady: the e-stop latch is still engaged, a motion runs, the robot refused to recover
                (the arm is back in ``FAULT`` with the cause), or no healthy state came within ``timeout``.
        """
        st = self.wait_connected(timeout)
        if st.state is ArmState.IDLE:
            return
        if st.state is ArmState.DISCONNECTED:
            raise ArmNotReady(f"recover: no robot state frame within {timeout:.0f} s ({st.cause})")
        if self.estop.engaged:
            raise ArmNotReady(f"recover: the e-stop latch is engaged ({self.estop.reason}); release it first")
        if st.state is ArmState.MOVING:
            raise ArmNotReady("recover: a motion is running")
        self.arm.to(ArmState.RECOVERING, f"recovery requested (was {st.label}: {st.cause})")
        with self._lock:
            self._active = None
            self._pending = None
        try:
            with self._robot_lock, self._cmd_lock:
                if self.estop.engaged:
                    raise RobotFaultError(f"e-stop engaged during the recovery ({self.estop.reason})")
                self.robot.recover(unlock=unlock)
                self._q_cmd = None
            t0 = time.monotonic()
            deadline = t0 + timeout
            while True:
                with self._lock:
                    state, t_state = self._state, self._state_time
                # healthy and at rest: the arm has reached the last setpoint it was sent, so holding the
                # measured joints next (the first setpoint after IDLE) implies no jump
                if (
                    state is not None
                    and t_state > t0
                    and not state.is_fault
                    and state.program_running
                    and float(np.max(np.abs(state.qd))) < 0.01
                ):
                    break
                if time.monotonic() > deadline:
                    raise RobotFaultError(
                        f"no healthy robot state at rest within {timeout:.0f} s after the recovery"
                    )
                if not self.loop_alive:
                    raise RobotFaultError("the servo loop is not running")
                time.sleep(self.period)
        except Exception as exc:
            kind = self._fault_kind(exc)
            self.arm.fault(kind, f"recovery failed: {exc}")
            raise ArmNotReady(f"recover: {exc}") from exc
        self.arm.to(ArmState.IDLE, "recovered: control restarted from the measured joints")

    def wait_connected(self, timeout: float) -> ArmStatus:
        """Wait (up to ``timeout`` s) until the loop has judged a first state frame (the arm leaves
        ``DISCONNECTED``); returns the arm status then."""
        deadline = time.monotonic() + timeout
        st = self.arm.status
        while st.state is ArmState.DISCONNECTED and time.monotonic() < deadline:
            time.sleep(0.01)
            st = self.arm.status
        return st

    def move_joints(self, q_goal: NDArray[np.float64], *, speed: float = 0.3, timeout: float = 30.0) -> None:
        """Move to joint positions ``q_goal`` (e.g. home before a scene reset), blocking until there.

        A jerk-limited joint-space motion at ``speed`` × the joint speed limits (not a straight line; for
        homing only), from the commanded joints (the measured ones after a recovery).

        Raises:
            ArmNotReady: the arm is not ``IDLE`` (state and cause in the message), the motion ended in a
                hold or fault, or it did not arrive within ``timeout``.
        """
        import ruckig

        q_goal = self.robot.check_joint_target(q_goal)
        refusal = "e-stop engaged" if self.estop.engaged else self.arm.refusal()
        if refusal is None:
            with self._lock:
                if self._active is not None or self._pending is not None:
                    refusal = "moving: a motion is still running"
                state, q_cmd = self._state, self._q_cmd
            if refusal is None and state is None:
                refusal = "no robot state yet"
        if refusal is not None:
            raise ArmNotReady(f"move_joints: {refusal}")
        if state is None:  # checked above; narrows the type
            raise ArmNotReady("move_joints: no robot state yet")
        q0 = q_cmd if q_cmd is not None else state.q
        dof = self.robot.dof
        inp = ruckig.InputParameter(dof)
        inp.current_position = list(q0)
        inp.current_velocity = [0.0] * dof
        inp.current_acceleration = [0.0] * dof
        inp.target_position = list(q_goal)
        inp.target_velocity = [0.0] * dof
        inp.target_acceleration = [0.0] * dof
        vmax = speed * self.robot.joint_velocity_limits
        inp.max_velocity = list(vmax)
        inp.max_acceleration = list(2.0 * vmax)
        inp.max_jerk = list(20.0 * vmax)
        traj = ruckig.Trajectory(dof)
        result = ruckig.Ruckig(dof).calculate(inp, traj)
        if result not in (ruckig.Result.Working, ruckig.Result.Finished):
            raise ArmNotReady(f"move_joints: ruckig could not plan the motion: {result}")
        home = MotionTarget(target_id=-2, pose=self.kin.forward(q_goal), gripper_open=True)
        dummy = LinearTrajectory(home.pose, home.pose, self.config.safety.limits, None)
        with self._lock:
            self._pending = _Motion(target=home, traj=dummy, plan_time=0.0, joint_traj=traj)
        if not self.wait_idle(timeout):
            raise ArmNotReady(f"move_joints: not there after {timeout} s ({self.arm.status.label})")
        st = self.arm.status
        if st.state is not ArmState.IDLE:
            raise ArmNotReady(f"move_joints: the motion ended in {st.label}: {st.cause}")
        # The setpoints are there; wait (up to 2 s) until the measured joints are too.
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:
            with self._lock:
                now = self._state
            if now is not None and float(np.max(np.abs(now.q - q_goal))) < 2e-3:
                break
            time.sleep(self.period)

    def submit(self, target: MotionTarget) -> MotionStatus:
        """Check and plan ``target``; on success the loop starts it at its next cycle.

        Returns the ``accepted`` or ``refused`` status (also passed to ``on_status``). Outside ``IDLE`` every
        target is refused with the arm state and its cause.
        """
        t0 = time.perf_counter()
        try:
            if self.estop.engaged:
                raise TargetRefused("estop", f"e-stop engaged ({self.estop.reason})")
            refusal = self.arm.refusal()
            if refusal is not None:
                raise TargetRefused("state", refusal)
            silent = self.watchdog.expired()
            if silent:
                raise TargetRefused("watchdog", f"watchdog: {silent}")
            with self._lock:
                if self._active is not None or self._pending is not None:
                    raise TargetRefused("busy", "a motion is still running")
                state = self._state
                q_cmd = self._q_cmd
            if state is None:
                raise TargetRefused("no_state", "no robot state yet")
            q_now = q_cmd if q_cmd is not None else state.q
            tcp_now = self.kin.forward(q_now)
            traj, path = check_target(
                target,
                config=self.config.safety,
                kin=self.kin,
                q_now=q_now,
                tcp_now=tcp_now,
                joint_velocity_limits=self.robot.joint_velocity_limits,
                period=self.period,
            )
        except TargetRefused as exc:
            self.stats.refused[exc.reason] = self.stats.refused.get(exc.reason, 0) + 1
            # the status carries the reason to the controller, which logs it once (as a warning)
            logger.debug("target %d refused (%s): %s", target.target_id, exc.reason, exc)
            reason = f"{exc.reason}: {exc}"[:512]
            status = MotionStatus(target_id=target.target_id, state="refused", reason=reason)
            self._emit(status)
            return status
        plan_time = time.perf_counter() - t0
        motion = _Motion(target=target, traj=traj, plan_time=plan_time, path=path)
        with self._lock:
            self._pending = motion
        self.stats.accepted += 1
        status = MotionStatus(target_id=target.target_id, state="accepted", plan_time=plan_time)
        self._emit(status)
        return status

    # ---- loop -----------------------------------------------------------------------------------------
    def start(self) -> None:
        """Run the loop in a thread."""
        if self._thread is not None:
            raise RuntimeError("driver loop already started")
        self._stop.clear()
        self._thread = threading.Thread(target=self.run, name="servo-loop", daemon=True)
        self._thread.start()

    def close(self, timeout: float = 5.0) -> None:
        """Stop the loop (the arm holds) and join the thread."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    def wait_idle(self, timeout: float) -> bool:
        """Block until no motion is pending or active (True) or ``timeout`` s passed (False)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                if self._active is None and self._pending is None:
                    return True
            time.sleep(0.005)
        return False

    def run(self) -> None:
        """The servo loop; returns only when :meth:`close` is called.

        A failure never ends it: an exception (link lost, a robot fault, a bug) becomes ``FAULT(kind)``,
        which the controller sees in the state messages and the statuses; the loop keeps reading the robot
        (so a recovery can follow) and publishes the last state while no frame arrives.
        """
        last_frame: float | None = None
        stale_since: float | None = None
        last_publish = 0.0
        while not self._stop.is_set():
            try:
                with self._robot_lock:
                    try:
                        state = self.robot.wait_state()
                    except StaleStateError as exc:
                        # A late frame: the robot's own watchdog holds the arm; a fault only if it lasts.
                        now = time.monotonic()
                        stale_since = stale_since or now
                        self.stats.stale += 1
                        if now - stale_since > self.config.stale_limit:
                            raise
                        logger.debug("late state frame: %s", exc)
                        continue
                stale_since = None
                t_cycle = time.perf_counter()
                if last_frame is not None:
                    self._record(self.stats.lateness, state.timestamp - last_frame - self.period)
                last_frame = state.timestamp
                with self._robot_lock:
                    self._cycle(state)
                self._record(self.stats.cycle_times, time.perf_counter() - t_cycle)
            except Exception as exc:
                kind = self._fault_kind(exc)
                if self.arm.status.state is not ArmState.RECOVERING:
                    if self.arm.fault(kind, f"{type(exc).__name__}: {exc}") and kind == "driver_error":
                        logger.exception("servo loop: %s", exc)
                    self._fail_active(f"fault:{kind}: {exc}", state="fault")
                now = time.monotonic()
                if now - last_publish > 0.1:
                    last_publish = now
                    with self._lock:
                        last = self._state
                    if last is not None:
                        self._publish(last)
                self._stop.wait(0.02)
                continue
            if self.config.pace_idle and self._active is None:
                time.sleep(self.period)
            else:
                time.sleep(0)  # let the other threads of the process run (a lock-step twin never blocks)

    def _fault_kind(self, exc: BaseException) -> str:
        """The fault kind of an exception from the robot, judged with the last state."""
        with self._lock:
            state = self._state
        if self.estop.engaged:
            return "estop"
        if isinstance(exc, StaleStateError | DeviceNotConnectedError | ConnectionError | OSError):
            return "link_lost"
        if isinstance(exc, RobotFaultError):
            if state is not None and state.emergency_stop:
                return "emergency_stop"
            if state is not None and state.protective_stop:
                return "protective_stop"
            text = str(exc).lower()
            if "protective" in text:
                return "protective_stop"
            if "emergency" in text:
                return "emergency_stop"
            return "program_ended"
        return "driver_error"

    def _record(self, buf: list[float], v: float) -> None:
        buf.append(v)
        if len(buf) > self._max_samples:
            del buf[: len(buf) // 2]

    def _publish(self, state: RobotState) -> None:
        try:
            self.on_state(state, self.mode)
        except Exception:
            logger.exception("state callback failed")

    def _send(self, q: F64) -> None:
        """Send one joint setpoint. The e-stop latch and the arm state are checked right before, under the
        command lock that :meth:`engage_estop` also holds: a setpoint never follows an engaged latch."""
        with self._cmd_lock:
            if self.estop.engaged:
                raise _NotSent("e-stop engaged")
            st = self.arm.state
            if st not in (ArmState.IDLE, ArmState.MOVING, ArmState.HOLDING):
                raise _NotSent(st.value)
            self.robot.servo_joints(q)

    def _stop_robot(self) -> None:
        with self._cmd_lock:
            try:
                self.robot.stop()
            except Exception as exc:
                logger.error("robot.stop() failed: %s", exc)

    def _check_robot(self, state: RobotState) -> None:
        """Faults the robot reports in its state frame (not while a recovery runs: it judges itself)."""
        st = self.arm.status
        if st.state in (ArmState.RECOVERING, ArmState.FAULT):
            return
        if state.emergency_stop:
            self.arm.fault("emergency_stop", "the robot reports an emergency stop")
        elif state.protective_stop:
            self.arm.fault("protective_stop", "the robot controller raised a protective stop")
        elif not state.program_running:
            reason = str(
                getattr(self.robot, "program_end_reason", "") or "the robot reports no running program"
            )
            self.arm.fault("program_ended", f"control program not running: {reason}")
        elif st.state is ArmState.DISCONNECTED:
            self.arm.to(ArmState.IDLE, "connected: first healthy state frame")

    def _cycle(self, state: RobotState) -> None:
        self.stats.cycles += 1
        with self._lock:
            if state.timestamp < self._resync_time:
                return  # read before a resync (e.g. before a twin reset teleported the arm)
            self._state = state
            self._state_time = time.monotonic()
        self._check_robot(state)
        arm = self.arm.status
        if arm.state is ArmState.FAULT or arm.state is ArmState.RECOVERING or self.estop.engaged:
            # The host does not command the arm: drop any motion, publish, send nothing.
            if arm.state is ArmState.FAULT:
                self._fail_active(f"fault:{arm.kind}: {arm.cause}", state="fault")
            self._q_cmd = None
            if self.stats.cycles % self.config.state_every == 0:
                self._publish(state)
            return
        with self._lock:
            if self._active is None and self._pending is not None and arm.state is ArmState.IDLE:
                self._active, self._pending = self._pending, None
                self._active.t_start = time.monotonic()
                started: _Motion | None = self._active
            else:
                started = None
            motion = self._active
        if started is not None:
            self.arm.to(ArmState.MOVING, f"target {started.target.target_id} started")
            self._emit(
                MotionStatus(target_id=started.target.target_id, state="moving", plan_time=started.plan_time)
            )
        if self._q_cmd is None:
            self._q_cmd = state.q.copy()
        if self.stats.cycles % self.config.state_every == 0:
            self._publish(state)
        try:
            self._command(state, motion)
        except _NotSent as exc:
            logger.debug("setpoint not sent: %s", exc)
        except RobotCommandError as exc:  # e.g. the robot was moved under us: stop it, a fault to recover
            logger.warning("setpoint refused by the robot (%s); stopping the arm", exc)
            self._stop_robot()
            self._q_cmd = None
            self.arm.fault("program_ended" if not state.program_running else "driver_error", str(exc))
            self._fail_active(f"fault:{self.arm.status.kind}: robot refused a setpoint: {exc}", state="fault")

    def _command(self, state: RobotState, motion: _Motion | None) -> None:
        arm = self.arm.status
        silent = self.watchdog.expired() if motion is not None else None
        if silent and motion is not None and not motion.braking and motion.joint_traj is None:
            self._brake(motion, silent)
        if motion is None:
            if arm.state is ArmState.HOLDING and arm.kind == "watchdog" and not self.watchdog.expired():
                self.arm.to(ArmState.IDLE, "heartbeats are back")
            if self._q_cmd is not None:
                self._send(self._q_cmd)
            return
        if motion.joint_traj is not None:
            motion.cycle += 1
            t = motion.cycle * self.period
            pos, _, _ = motion.joint_traj.at_time(min(t, motion.joint_traj.duration))
            q = np.asarray(pos, dtype=np.float64)
            self._send(q)
            self._q_cmd = q
            if t >= motion.joint_traj.duration:
                with self._lock:
                    self._active = None
                self.arm.to(ArmState.IDLE, "joint motion arrived")
        elif motion.phase == "arm":
            self._arm_step(motion, state)
        else:
            self._gripper_step(motion, state)

    def _brake(self, motion: _Motion, silent: str) -> None:
        """Watchdog: replace the rest of ``motion`` by a jerk-limited stop along the same line, on the joints
        already solved for it (:func:`~metadp_deploy.motion.joint_path.brake_along`); ``HOLDING``."""
        if motion.path is None:
            raise RuntimeError("a straight-line motion without its joint path")
        t = motion.cycle * self.period
        motion.traj, motion.path = brake_along(motion.path, motion.traj, t, self.period)
        motion.cycle = 0
        motion.braking = True
        self.stats.holds += 1
        self.arm.to(ArmState.HOLDING, f"watchdog: {silent}; braking along the path", kind="watchdog")
        self._emit(
            MotionStatus(
                target_id=motion.target.target_id, state="holding", reason=f"holding:watchdog: {silent}"
            )
        )

    def _hold(self, motion: _Motion, kind: str, cause: str) -> None:
        """End ``motion`` in ``HOLDING(kind)`` (the arm holds the last setpoint under the host's control)."""
        self.arm.to(ArmState.HOLDING, cause, kind=kind)
        self._fail_active(f"holding:{kind}: {cause}", state="holding")

    def _arm_step(self, motion: _Motion, state: RobotState) -> None:
        motion.cycle += 1
        t = motion.cycle * self.period
        if self._q_cmd is None:
            raise RuntimeError("no commanded joint state")
        lag = float(np.linalg.norm(self.kin.forward(state.q)[:3] - self.kin.forward(self._q_cmd)[:3]))
        if lag > self.config.tracking_limit:
            # The arm does not follow (blocked by an obstacle, or a collision): stop it. The host no longer
            # commands it: FAULT(tracking) until an explicit recovery restarts from the measured joints.
            self._stop_robot()
            self._q_cmd = None
            self.stats.refused["tracking"] = self.stats.refused.get("tracking", 0) + 1
            cause = (
                f"tracking error: the TCP is {lag * 1e3:.0f} mm from the commanded pose "
                f"(limit {self.config.tracking_limit * 1e3:.0f} mm); blocked or in collision"
            )
            self.arm.fault("tracking", cause)
            self._fail_active(f"fault:tracking: {cause}", state="fault")
            return
        if motion.path is None:
            raise RuntimeError("a straight-line motion without its joint path")
        q = motion.path.at(t)
        self._send(q)
        self._q_cmd = q
        if t >= motion.path.duration - 1e-9:
            if motion.braking:
                self._fail_active(f"holding:watchdog: {self.arm.status.cause}", state="holding")
                return
            motion.phase = "gripper"
            motion.gripper_cycles = 0
            if state.gripper.is_open != motion.target.gripper_open:
                with self._cmd_lock:
                    if self.estop.engaged:
                        raise _NotSent("e-stop engaged")
                    self.robot.set_gripper(motion.target.gripper_open)
            else:  # nothing to wait for
                motion.gripper_cycles = math.ceil(self.config.gripper_timeout / self.period)

    def _gripper_step(self, motion: _Motion, state: RobotState) -> None:
        if self._q_cmd is None:
            raise RuntimeError("no commanded joint state")
        self._send(self._q_cmd)
        now = time.monotonic()
        # Gripper time runs on the robot's clock (cycles × period), so a late or lock-step robot is judged
        # by what it did, not by the host's wall clock.
        motion.gripper_cycles += 1
        t_g = motion.gripper_cycles * self.period
        motion.gripper_hist.append((t_g, state.gripper.width))
        settle = self.config.gripper_settle
        old = [w for (t, w) in motion.gripper_hist if t_g - t >= settle]
        stale = state.gripper.stale
        settled = not stale and bool(old) and abs(old[-1] - state.gripper.width) < 5e-4 and t_g > settle
        if stale and t_g >= self.config.gripper_timeout:
            # the gripper cannot be read: never report a stale width as arrived
            self._hold(motion, "gripper", "the gripper state is stale (its link is down); arrival unknown")
            return
        if settled or t_g >= self.config.gripper_timeout:
            goal = motion.traj.goal
            err_p = float(np.linalg.norm(state.tcp_pose[:3] - goal[:3]))
            err_r = quat_angle(state.tcp_pose[3:], goal[3:])
            status = MotionStatus(
                target_id=motion.target.target_id,
                state="arrived",
                plan_time=motion.plan_time,
                motion_time=now - motion.t_start,
                pose_error=np.array([err_p, err_r]),
            )
            with self._lock:
                self._active = None
            self.arm.to(ArmState.IDLE, f"target {motion.target.target_id} arrived")
            self._emit(status)

    def _fail_active(self, reason: str, state: str = "holding") -> None:
        with self._lock:
            motion, self._active, self._pending = self._active, None, None
        if motion is not None:
            self._emit(MotionStatus(target_id=motion.target.target_id, state=state, reason=reason[:512]))

    def _emit(self, status: MotionStatus) -> None:
        try:
            self.on_status(status)
        except Exception:
            logger.exception("status callback failed")

    # ---- diagnostics --------------------------------------------------------------------------------
    def timing_summary(self) -> dict[str, float]:
        """p50/p99/max of the loop's compute time and frame lateness, microseconds."""
        out: dict[str, float] = {}
        for name, buf in (("cycle", self.stats.cycle_times), ("lateness", self.stats.lateness)):
            if buf:
                arr = np.asarray(buf) * 1e6
                out[f"{name}_p50_us"] = float(np.percentile(arr, 50))
                out[f"{name}_p99_us"] = float(np.percentile(arr, 99))
                out[f"{name}_max_us"] = float(np.max(arr))
        return out


def pose_error(a: F64, b: F64) -> tuple[float, float]:
    """Position (m) and orientation (rad) difference of two ``(7,)`` poses."""
    return float(np.linalg.norm(a[:3] - b[:3])), quat_angle(a[3:], b[3:])
