"""Safety checks of keypose targets, the watchdog and the emergency-stop latch (no Zenoh here).

A target is refused (with a logged reason, and the arm holds) when it is

- malformed or NaN (already caught by :mod:`metadp_deploy.runtime.messages`),
- from an unexpected sender or stale (older than ``max_target_age``),
- outside the workspace box,
- asking for a speed above the configured Cartesian limits,
- unreachable by IK along the straight path (no solution, joint limits, branch switch, singularity), or
- requiring a joint speed above ``joint_velocity_fraction`` × the robot's joint speed limits.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time

import numpy as np
from numpy.typing import NDArray

from metadp_deploy.motion import (
    ArmKinematics,
    CartesianLimits,
    IKError,
    JointPath,
    LinearTrajectory,
    PlanningError,
    plan_linear,
)
from metadp_deploy.motion.joint_path import sample_times
from metadp_deploy.runtime.messages import MotionTarget

F64 = NDArray[np.float64]

__all__ = ["EStopLatch", "SafetyConfig", "TargetRefused", "Watchdog", "check_target", "joint_path"]


class TargetRefused(RuntimeError):
    """A target failed a safety check; ``reason`` is a short key, the message the details."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


@dataclasses.dataclass(frozen=True)
class SafetyConfig:
    """Limits the driver enforces.

    Attributes:
        workspace_lo: ``(3,)`` lower corner of the allowed TCP box in the base frame, m.
        workspace_hi: ``(3,)`` upper corner, m.
        limits: Cartesian velocity/acceleration/jerk limits of the straight-line motions.
        joint_velocity_fraction: the joint path may use at most this fraction of the robot's joint speed
        limits.
        max_target_age: targets stamped longer ago than this are refused, s.
        allowed_senders: names that may send targets.
        watchdog_timeout: hold when a watched role's heartbeat is older than this, s.
        watched_roles: roles whose heartbeats the driver needs while it moves the arm.
        max_motion_duration: refuse motions planned longer than this, s.
    """

    workspace_lo: tuple[float, float, float] = (-0.7, -0.7, 0.0)
    workspace_hi: tuple[float, float, float] = (0.7, 0.7, 0.8)
    limits: CartesianLimits = dataclasses.field(default_factory=CartesianLimits)
    joint_velocity_fraction: float = 0.8
    max_joint_acceleration: float = 15.0
    max_target_age: float = 0.5
    allowed_senders: tuple[str, ...] = ("controller",)
    watchdog_timeout: float = 0.5
    watched_roles: tuple[str, ...] = ("controller", "policy")
    max_motion_duration: float = 20.0

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.workspace_lo, float), np.asarray(self.workspace_hi, float)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(lo < hi):
            raise ValueError(
                f"workspace_lo/hi: expected 3-vectors with lo < hi, "
                f"got {self.workspace_lo}, {self.workspace_hi}"
            )
        if not math.isfinite(self.max_joint_acceleration) or self.max_joint_acceleration <= 0:
            raise ValueError(
                f"max_joint_acceleration: expected a positive number, got {self.max_joint_acceleration}"
            )
        if not 0 < self.joint_velocity_fraction <= 1:
            raise ValueError(f"joint_velocity_fraction: expected (0, 1], got {self.joint_velocity_fraction}")
        for name in ("max_target_age", "watchdog_timeout", "max_motion_duration"):
            v = getattr(self, name)
            if not math.isfinite(v) or v <= 0:
                raise ValueError(f"{name}: expected a positive number, got {v}")


def joint_path(
    traj: LinearTrajectory, kin: ArmKinematics, q_start: F64, period: float, *, native: bool = True
) -> JointPath:
    """IK of ``traj`` sampled every ``period`` s (as the servo loop will), keeping the branch of ``q_start``.

    The only IK of a motion: the driver streams these samples (:meth:`JointPath.at`) and solves nothing in
    its loop. Every sample is solved and checked before the motion may start.

    ``native=True`` (default): the poses are sampled in one vectorised step
    (:meth:`LinearTrajectory.sample_poses`) and solved by :meth:`ArmKinematics.solve_path`, for a UR arm in
    one call of the compiled extension (it raises RuntimeError when the extension lacks it). ``native=False``:
    the Python reference, ``kin.solve(traj.sample(t).pose, q)`` sample by sample (the tests and the
    benchmarks compare the two).

    Returns:
        the path: ``times (n,)`` = ``period, 2 period, ...``, the last one ``traj.duration``; ``qs (n, dof)``,
        the last row the goal; ``q_start``.

    Raises:
        IKError: a sample has no acceptable solution (``.index`` says which).
    """
    times = sample_times(traj.duration, period)
    q0 = np.array(q_start, dtype=np.float64)
    poses = traj.sample_poses(times) if native else np.array([traj.sample(float(t)).pose for t in times])
    qs = kin.solve_path(poses, q0, native=native)
    return JointPath(times, qs, q0)


def check_target(
    target: MotionTarget,
    *,
    config: SafetyConfig,
    kin: ArmKinematics,
    q_now: F64,
    tcp_now: F64,
    joint_velocity_limits: F64,
    period: float,
    now: float | None = None,
) -> tuple[LinearTrajectory, JointPath]:
    """Run every check on ``target`` and plan its motion.

    Args:
        target: a validated :class:`MotionTarget`.
        config: the limits.
        kin: the arm's kinematics.
        q_now: ``(dof,)`` current (commanded) joints.
        tcp_now: ``(7,)`` current TCP pose (the motion starts here).
        joint_velocity_limits: ``(dof,)`` rad/s.
        period: servo period, s.
        now: ``time.time()`` (for the age check).

    Returns:
        ``(trajectory, joint path)``: the Cartesian plan and its IK at the servo period, which the driver
        executes as is.

    Raises:
        TargetRefused: a check failed (``reason``: ``sender``, ``stale``, ``workspace``, ``speed``, ``ik``,
            ``joint_speed``, ``duration``, ``plan``).
    """
    t_now = time.time() if now is None else now
    if target.sender not in config.allowed_senders:
        raise TargetRefused("sender", f"target from unexpected sender {target.sender!r}")
    age = t_now - target.stamp
    if age > config.max_target_age:
        raise TargetRefused("stale", f"target is {age:.3f} s old (max {config.max_target_age} s)")
    pos = target.pose[:3]
    lo, hi = np.asarray(config.workspace_lo), np.asarray(config.workspace_hi)
    if np.any(pos < lo) or np.any(pos > hi):
        raise TargetRefused(
            "workspace",
            f"target position {np.round(pos, 4).tolist()} is outside the workspace box "
            f"{lo.tolist()}..{hi.tolist()}",
        )
    lim = config.limits
    if target.max_linear_velocity > lim.linear_velocity or target.max_angular_velocity > lim.angular_velocity:
        raise TargetRefused(
            "speed",
            f"requested speed {target.max_linear_velocity} m/s, {target.max_angular_velocity} rad/s "
            "exceeds the "
            f"limits {lim.linear_velocity} m/s, {lim.angular_velocity} rad/s",
        )
    if target.max_linear_velocity > 0 or target.max_angular_velocity > 0:
        lim = dataclasses.replace(
            lim,
            linear_velocity=target.max_linear_velocity or lim.linear_velocity,
            angular_velocity=target.max_angular_velocity or lim.angular_velocity,
        )
    try:
        traj = plan_linear(tcp_now, target.pose, lim)
    except (PlanningError, ValueError) as exc:
        raise TargetRefused("plan", f"planning failed: {exc}") from exc
    if traj.duration > config.max_motion_duration:
        raise TargetRefused(
            "duration", f"motion would take {traj.duration:.1f} s (max {config.max_motion_duration} s)"
        )
    try:
        path = joint_path(traj, kin, q_now, period)
    except IKError as exc:
        raise TargetRefused("ik", f"not reachable along the straight line: {exc}") from exc
    times, qs = path.times, path.qs
    prev = np.vstack([q_now[None], qs[:-1]])
    dt = np.diff(np.concatenate([[0.0], times]))
    dt = np.where(dt > 0, dt, period)
    speed = np.abs(qs - prev) / dt[:, None]
    allowed = config.joint_velocity_fraction * joint_velocity_limits
    over = speed > allowed[None]
    if np.any(over):
        i, j = np.argwhere(over)[0]
        raise TargetRefused(
            "joint_speed",
            f"joint {j} would move at {speed[i, j]:.2f} rad/s at t={times[i]:.2f} s "
            f"(limit {allowed[j]:.2f} rad/s): the straight line passes too close to a singularity",
        )
    # Joint accelerations along the path (the path starts and ends at rest).
    vel = np.vstack([np.zeros((1, qs.shape[1])), (qs - prev) / dt[:, None], np.zeros((1, qs.shape[1]))])
    acc = np.abs(np.diff(vel, axis=0)) / period
    if acc.size and float(acc.max()) > config.max_joint_acceleration:
        i, j = np.unravel_index(int(np.argmax(acc)), acc.shape)
        raise TargetRefused(
            "joint_acceleration",
            f"joint {j} would accelerate at {acc[i, j]:.1f} rad/s² "
            f"(limit {config.max_joint_acceleration} rad/s²)",
        )
    return traj, path


class Watchdog:
    """Tracks heartbeats per role on this host's monotonic clock.

    Independent of Zenoh liveliness: a frozen node (socket open, no progress) stops sending heartbeats and is
    noticed after ``timeout`` seconds, not after the transport lease.
    """

    def __init__(self, roles: tuple[str, ...], timeout: float) -> None:
        self.roles = roles
        self.timeout = timeout
        self._last: dict[str, float] = {}
        self._lock = threading.Lock()

    def beat(self, role: str, t: float | None = None) -> None:
        """Record a heartbeat of ``role`` (now, or at monotonic time ``t``)."""
        with self._lock:
            self._last[role] = time.monotonic() if t is None else t

    def expired(self, now: float | None = None) -> str | None:
        """The first silent role as text (``"policy silent for 0.61 s"``), or None when all are fresh."""
        t = time.monotonic() if now is None else now
        with self._lock:
            for role in self.roles:
                last = self._last.get(role)
                if last is None:
                    return f"no heartbeat from {role} yet"
                if t - last > self.timeout:
                    return f"{role} silent for {t - last:.2f} s (timeout {self.timeout} s)"
        return None


class EStopLatch:
    """Emergency-stop state: engaged by an :class:`~metadp_deploy.runtime.messages.EStop` and latched."""

    def __init__(self) -> None:
        self._engaged = False
        self.reason = ""
        self._lock = threading.Lock()

    def engage(self, reason: str) -> None:
        with self._lock:
            self._engaged = True
            self.reason = reason or "emergency stop"

    def release(self) -> None:
        with self._lock:
            self._engaged = False
            self.reason = ""

    @property
    def engaged(self) -> bool:
        with self._lock:
            return self._engaged
