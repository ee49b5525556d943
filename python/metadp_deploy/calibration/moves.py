"""Point-to-point joint moves over the common robot interface, and waiting for the arm to be at rest.

Used by calibration (visit the generated poses) and by the scripted capture operator. The move streams
one setpoint per control period (:meth:`Robot.wait_state` then :meth:`Robot.servo_joints`) along a
minimum-jerk profile whose peak joint speed stays below ``speed_fraction`` of the joint limits.
"""

from __future__ import annotations

import logging
import math
import time

import numpy as np
from numpy.typing import NDArray

from metadp_deploy.robots.base import Robot, RobotState

logger = logging.getLogger(__name__)


class MotionTimeoutError(RuntimeError):
    """The arm did not reach or settle at the target in time."""


def min_jerk(s: float) -> float:
    """Minimum-jerk blend ``10 s³ − 15 s⁴ + 6 s⁵`` for ``s`` in [0, 1]."""
    s = min(1.0, max(0.0, s))
    return s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)


def move_duration(dq: NDArray[np.float64], v_max: NDArray[np.float64], *, min_duration: float = 0.1) -> float:
    """Duration (s) of a minimum-jerk move by ``dq`` (rad) whose peak speed (1.875 × mean) stays "
    "below ``v_max``."""
    ratios = np.abs(dq) / np.maximum(v_max, 1e-9)
    return max(min_duration, 1.875 * float(ratios.max(initial=0.0)))


def is_at_rest(state: RobotState, *, qd_tol: float = 2e-3) -> bool:
    """True when every joint speed is below ``qd_tol`` rad/s."""
    return bool(np.all(np.abs(state.qd) < qd_tol))


def wait_until_at_rest(
    robot: Robot,
    *,
    qd_tol: float = 2e-3,
    frames: int = 10,
    timeout: float = 5.0,
    hold: NDArray[np.float64] | None = None,
) -> RobotState:
    """Wait for ``frames`` consecutive state frames with all joint speeds below ``qd_tol``.

    Args:
        hold: keep streaming this joint setpoint meanwhile (a servoing robot needs its setpoint renewed).

    Raises:
        MotionTimeoutError: not at rest within ``timeout`` seconds (host clock).
    """
    deadline = time.monotonic() + timeout
    calm = 0
    while True:
        state = robot.wait_state()
        calm = calm + 1 if is_at_rest(state, qd_tol=qd_tol) else 0
        if calm >= frames:
            return state
        if time.monotonic() > deadline:
            raise MotionTimeoutError(
                f"{robot}: not at rest after {timeout:g} s (max joint speed "
                f"{np.abs(state.qd).max():.4f} rad/s)"
            )
        if hold is not None:
            robot.servo_joints(hold)


def move_joints(
    robot: Robot,
    q_target: NDArray[np.float64],
    *,
    speed_fraction: float = 0.25,
    tolerance: float = 2e-3,
    settle_timeout: float = 5.0,
) -> RobotState:
    """Move to ``q_target`` ``(dof,)`` rad and wait until the arm is there and at rest.

    The target is validated first (:meth:`Robot.check_joint_target`; nothing moves on an invalid one).

    Raises:
        RobotCommandError: invalid target.
        ValueError: ``speed_fraction`` outside (0, 1].
        MotionTimeoutError: the arm did not reach the target within ``tolerance`` rad.
    """
    if not 0.0 < speed_fraction <= 1.0:
        raise ValueError(f"speed_fraction: expected (0, 1], got {speed_fraction}")
    target = robot.check_joint_target(q_target)
    state = robot.wait_state()
    q0 = np.asarray(state.q, dtype=np.float64)
    dq = target - q0
    duration = move_duration(dq, np.asarray(robot.joint_velocity_limits) * speed_fraction)
    steps = max(1, math.ceil(duration * robot.control_rate_hz))
    for k in range(1, steps + 1):
        robot.servo_joints(q0 + min_jerk(k / steps) * dq)
        state = robot.wait_state()
    robot.servo_joints(target)
    state = wait_until_at_rest(robot, timeout=settle_timeout, hold=target)
    err = float(np.abs(np.asarray(state.q) - target).max())
    if err > tolerance:
        raise MotionTimeoutError(
            f"{robot}: stopped {err:.4f} rad from the target (tolerance {tolerance} rad)"
        )
    return state
