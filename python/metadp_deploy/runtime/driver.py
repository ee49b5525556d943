"""The driver's servo loop: keypose targets in, joint setpoints out at the robot's rate (no Zenoh here).

:class:`DriverCore` owns the robot. Its loop (:meth:`DriverCore.run`, one thread, clocked by the robot's
``wait_state``) does, every control period:

1. read the state frame (the clock);
2. if the e-stop is latched: stop (``robot.stop()``) once and keep holding;
3. if the watchdog has expired while moving: brake along the path to rest (jerk-limited) and hold;
4. if a motion is active: sample the trajectory at ``n · period``, solve IK from the last setpoint (branch
   kept),
   and send the setpoint; on arrival command the gripper, wait for it, and report ``arrived``;
5. otherwise hold (send the last setpoint again).

:meth:`DriverCore.submit` (called from the node's receive thread) runs every safety check and plans the motion
before handing it to the loop, so an invalid target never reaches the robot. Events are reported through
the ``on_status`` callback (a :class:`MotionStatus`).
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

from metadp_deploy.motion import ArmKinematics, IKError, LinearTrajectory
from metadp_deploy.motion.rotations import quat_angle
from metadp_deploy.robots.base import Robot, RobotCommandError, RobotState, StaleStateError
from metadp_deploy.runtime.messages import MotionStatus, MotionTarget
from metadp_deploy.runtime.safety import EStopLatch, SafetyConfig, TargetRefused, Watchdog, check_target

logger = logging.getLogger(__name__)

F64 = NDArray[np.float64]

__all__ = ["DriverConfig", "DriverCore", "DriverStats"]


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
    target: MotionTarget
    traj: LinearTrajectory
    plan_time: float
    joint_traj: Any = None  # a ruckig Trajectory in joint space (homing), instead of ``traj``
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


class DriverCore:
    """Safety checks, planning and the servo loop for one robot.

    Args:
        robot: a connected robot.
        kinematics: its kinematics (base and tool transforms matching the reported TCP pose).
        config: driver settings.
        on_status: called with every :class:`MotionStatus` (from the loop or the submitting thread).
        on_state: called every ``state_every`` cycles with the state and the driver mode.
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
        self.stats = DriverStats()
        self._lock = threading.Lock()
        self._pending: _Motion | None = None
        self._active: _Motion | None = None
        self._stop = threading.Event()
        self._stopped_for_estop = False
        self._holding_reason = ""
        self._q_cmd: F64 | None = None
        self._state: RobotState | None = None
        self._thread: threading.Thread | None = None
        self._max_samples = 20000

    # ---- inputs (any thread) ------------------------------------------------------------------------
    @property
    def mode(self) -> str:
        """``"estopped"``, ``"holding"`` (watchdog), ``"moving"`` or ``"idle"``."""
        if self.estop.engaged:
            return "estopped"
        if self._holding_reason:
            return "holding"
        with self._lock:
            return "moving" if (self._active is not None or self._pending is not None) else "idle"

    def heartbeat(self, role: str) -> None:
        """A validated heartbeat of ``role`` arrived."""
        self.watchdog.beat(role)

    def engage_estop(self, reason: str) -> None:
        """Stop now and latch (``robot.stop()`` right away and again from the loop); targets are refused."""
        self.estop.engage(reason)
        with self._lock:
            self._pending = None
        logger.warning("e-stop engaged: %s", reason)
        with self._robot_lock, contextlib.suppress(Exception):
            self.robot.stop()

    def release_estop(self) -> None:
        """Release the latch (the arm stays where it is; a new target is needed to move)."""
        self.estop.release()
        self._emit(MotionStatus(target_id=-1, state="released"))

    def resync(self) -> None:
        """Forget the commanded joints (after the robot was moved externally, e.g. a twin reset); the next
        cycle holds the measured position. Call with the robot lock held or the loop idle."""
        with self._lock:
            self._active = None
            self._pending = None
            self._q_cmd = None
            self._state = None

    def move_joints(self, q_goal: NDArray[np.float64], *, speed: float = 0.3, timeout: float = 30.0) -> None:
        """Move to joint positions ``q_goal`` (e.g. home before a scene reset), blocking until there.

        A jerk-limited joint-space motion at ``speed`` × the joint speed limits (not a straight line; for
        homing only). Raises RuntimeError when the e-stop is engaged, a motion is running, or it times out.
        """
        import ruckig

        q_goal = self.robot.check_joint_target(q_goal)
        if self.estop.engaged:
            raise RuntimeError(f"move_joints: e-stop engaged ({self.estop.reason})")
        with self._lock:
            if self._active is not None or self._pending is not None:
                raise RuntimeError("move_joints: a motion is still running")
            state, q_cmd = self._state, self._q_cmd
        if state is None:
            raise RuntimeError("move_joints: no robot state yet")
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
            raise RuntimeError(f"move_joints: ruckig could not plan the motion: {result}")
        home = MotionTarget(target_id=-2, pose=self.kin.forward(q_goal), gripper_open=True)
        dummy = LinearTrajectory(home.pose, home.pose, self.config.safety.limits, None)
        with self._lock:
            self._pending = _Motion(target=home, traj=dummy, plan_time=0.0, joint_traj=traj)
        if not self.wait_idle(timeout):
            raise RuntimeError(f"move_joints: not there after {timeout} s")

    def submit(self, target: MotionTarget) -> MotionStatus:
        """Check and plan ``target``; on success the loop starts it at its next cycle.

        Returns the ``accepted`` or ``refused`` status (also passed to ``on_status``).
        """
        t0 = time.perf_counter()
        try:
            if self.estop.engaged:
                raise TargetRefused("estop", f"e-stop engaged ({self.estop.reason})")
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
            traj, _ = check_target(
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
            logger.warning("target %d refused (%s): %s", target.target_id, exc.reason, exc)
            status = MotionStatus(target_id=target.target_id, state="refused", reason=f"{exc.reason}: {exc}")
            self._emit(status)
            return status
        plan_time = time.perf_counter() - t0
        motion = _Motion(target=target, traj=traj, plan_time=plan_time)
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
        """The servo loop; returns when :meth:`close` is called or the robot link fails."""
        last_frame: float | None = None
        stale_since: float | None = None
        while not self._stop.is_set():
            try:
                with self._robot_lock:
                    try:
                        state = self.robot.wait_state()
                    except StaleStateError as exc:
                        # A late frame: the robot's own watchdog holds the arm; give up only if it lasts.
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
            except Exception as exc:  # a failed link ends the loop; the robot's own watchdog holds the arm
                logger.exception("servo loop stopped: %s", exc)
                self._fail_active(f"driver error: {exc}")
                break
            if self.config.pace_idle and self._active is None:
                time.sleep(self.period)
            else:
                time.sleep(0)  # let the other threads of the process run (a lock-step twin never blocks)

    def _record(self, buf: list[float], v: float) -> None:
        buf.append(v)
        if len(buf) > self._max_samples:
            del buf[: len(buf) // 2]

    def _cycle(self, state: RobotState) -> None:
        self.stats.cycles += 1
        with self._lock:
            self._state = state
            if self._active is None and self._pending is not None:
                self._active, self._pending = self._pending, None
                self._active.t_start = time.monotonic()
                self._emit(
                    MotionStatus(
                        target_id=self._active.target.target_id,
                        state="moving",
                        plan_time=self._active.plan_time,
                    )
                )
            motion = self._active
        if self._q_cmd is None:
            self._q_cmd = state.q.copy()
        if self.stats.cycles % self.config.state_every == 0:
            self.on_state(state, self.mode)
        if self.estop.engaged:
            if not self._stopped_for_estop:
                self.robot.stop()
                self._stopped_for_estop = True
                self._q_cmd = None
                self._fail_active(f"e-stop: {self.estop.reason}", state="estopped")
            return
        if self._stopped_for_estop:
            self._stopped_for_estop = False
            self._q_cmd = state.q.copy()
        silent = self.watchdog.expired() if motion is not None else None
        if silent and motion is not None and not motion.braking and motion.joint_traj is None:
            t = motion.cycle * self.period
            motion.traj = motion.traj.brake(t)
            motion.cycle = 0
            motion.braking = True
            self.stats.holds += 1
            self._holding_reason = f"watchdog: {silent}"
            logger.warning("holding: %s", self._holding_reason)
            self._emit(
                MotionStatus(target_id=motion.target.target_id, state="holding", reason=self._holding_reason)
            )
        if motion is None:
            if self._holding_reason and not self.watchdog.expired():
                self._holding_reason = ""
            try:
                self.robot.servo_joints(self._q_cmd)
            except RobotCommandError as exc:  # e.g. the robot was moved under us: hold where it is
                logger.warning("hold setpoint refused (%s); stopping and holding the measured position", exc)
                self.robot.stop()
                self._q_cmd = None
            return
        if motion.joint_traj is not None:
            motion.cycle += 1
            t = motion.cycle * self.period
            pos, _, _ = motion.joint_traj.at_time(min(t, motion.joint_traj.duration))
            self._q_cmd = np.asarray(pos, dtype=np.float64)
            self.robot.servo_joints(self._q_cmd)
            if t >= motion.joint_traj.duration:
                with self._lock:
                    self._active = None
        elif motion.phase == "arm":
            self._arm_step(motion, state)
        else:
            self._gripper_step(motion, state)

    def _arm_step(self, motion: _Motion, state: RobotState) -> None:
        motion.cycle += 1
        t = motion.cycle * self.period
        if self._q_cmd is None:
            raise RuntimeError("no commanded joint state")
        lag = float(np.linalg.norm(self.kin.forward(state.q)[:3] - self.kin.forward(self._q_cmd)[:3]))
        if lag > self.config.tracking_limit:
            # The arm does not follow (blocked by an obstacle, or a collision): stop and hold where it is
            # (the next cycles stream the measured position).
            self.robot.stop()
            self._q_cmd = None
            self.stats.refused["tracking"] = self.stats.refused.get("tracking", 0) + 1
            logger.warning("holding: tracking error %.1f mm", lag * 1e3)
            self._fail_active(
                f"tracking error: the TCP is {lag * 1e3:.0f} mm from the commanded pose "
                f"(limit {self.config.tracking_limit * 1e3:.0f} mm); blocked or in collision",
                state="holding",
            )
            return
        try:
            q = self.kin.solve(motion.traj.sample(t).pose, self._q_cmd)
        except IKError as exc:  # pre-checked; reaching this means the model and the path disagree
            self.robot.servo_joints(self._q_cmd)
            self._fail_active(f"IK failed during the motion: {exc}", state="holding")
            return
        try:
            self.robot.servo_joints(q)
        except RobotCommandError as exc:
            self.robot.servo_joints(self._q_cmd)
            self._fail_active(f"robot refused a setpoint: {exc}", state="holding")
            return
        self._q_cmd = q
        if t >= motion.traj.duration:
            if motion.braking:
                self._fail_active(self._holding_reason or "braked", state="holding")
                return
            motion.phase = "gripper"
            motion.gripper_cycles = 0
            if state.gripper.is_open != motion.target.gripper_open:
                self.robot.set_gripper(motion.target.gripper_open)
            else:  # nothing to wait for
                motion.gripper_cycles = math.ceil(self.config.gripper_timeout / self.period)

    def _gripper_step(self, motion: _Motion, state: RobotState) -> None:
        if self._q_cmd is None:
            raise RuntimeError("no commanded joint state")
        self.robot.servo_joints(self._q_cmd)
        now = time.monotonic()
        # Gripper time runs on the robot's clock (cycles × period), so a late or lock-step robot is judged
        # by what it did, not by the host's wall clock.
        motion.gripper_cycles += 1
        t_g = motion.gripper_cycles * self.period
        motion.gripper_hist.append((t_g, state.gripper.width))
        settle = self.config.gripper_settle
        old = [w for (t, w) in motion.gripper_hist if t_g - t >= settle]
        settled = bool(old) and abs(old[-1] - state.gripper.width) < 5e-4 and t_g > settle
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
            self._emit(status)

    def _fail_active(self, reason: str, state: str = "holding") -> None:
        with self._lock:
            motion, self._active, self._pending = self._active, None, None
        if motion is not None:
            self._emit(MotionStatus(target_id=motion.target.target_id, state=state, reason=reason))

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
