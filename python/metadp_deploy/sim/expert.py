"""Scripted expert execution: smooth Cartesian motions through keyposes at the robot's control rate.

A task's expert yields :class:`Keypose` objects one at a time (each computed from the scene as it is when
the previous one has been reached, e.g. the release pose from the measured grasp). :func:`execute_keypose`
moves the TCP there along straight lines (position) and slerp (orientation) with a minimum-jerk time law,
solving IK at every control period, then operates the gripper and holds still for a short settle time (so
the keyframe has zero joint velocity, as the keypose heuristics of PerAct/3D Diffuser Actor expect).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence

import numpy as np
from numpy.typing import NDArray

from metadp_deploy.robots.base import RobotState
from metadp_deploy.sim.robots import SimRobot

__all__ = ["ExpertError", "Keypose", "execute_keypose", "min_jerk", "slerp_matrix", "top_down"]


class ExpertError(RuntimeError):
    """The scripted expert could not continue (unreachable pose, IK failure, timeout)."""


@dataclasses.dataclass(frozen=True)
class Keypose:
    """One keypose of a scripted demonstration.

    Attributes:
        label: the meta-manipulation label of the stage that ends here (stage ``n`` ends at keyframe ``n+1``).
        T_base_tcp: ``(4, 4)`` TCP target in the robot base frame.
        gripper_open: gripper state at the keypose (the change is made after arriving).
        via: intermediate TCP poses ``(4, 4)`` passed through on the way (not keyframes).
        speed: peak TCP speed of the motion, m/s.
        settle: time to hold still after arriving (and after the gripper action), s.
        gripper_force: grip force when closing, newtons (None: the gripper's default).
        joint_space: reach each target by a min-jerk joint-space move (for large reorientations in free
            space) instead of a straight TCP line.
    """

    label: str
    T_base_tcp: NDArray[np.float64]
    gripper_open: bool
    via: tuple[NDArray[np.float64], ...] = ()
    speed: float = 0.25
    settle: float = 0.08
    gripper_force: float | None = None
    joint_space: bool = False


def top_down(position: Sequence[float], yaw: float) -> NDArray[np.float64]:
    """``T_base_tcp`` with the tool z axis pointing down and the finger (y) axis at ``yaw`` about world z."""
    c, s = math.cos(yaw), math.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = position
    return T


def min_jerk(s: float) -> float:
    """Minimum-jerk time law on ``s`` in [0, 1]: position fraction (peak rate 1.875 at s = 0.5)."""
    return float(10 * s**3 - 15 * s**4 + 6 * s**5)


def _quat(R: NDArray[np.float64]) -> NDArray[np.float64]:
    from metadp_deploy.sim.world import matrix_to_pose

    T = np.eye(4)
    T[:3, :3] = R
    return matrix_to_pose(T)[3:]


def _rot(q: NDArray[np.float64]) -> NDArray[np.float64]:
    from metadp_deploy.sim.world import pose_to_matrix

    return pose_to_matrix(np.array([0, 0, 0, *q]))[:3, :3]


def slerp_matrix(R0: NDArray[np.float64], R1: NDArray[np.float64], t: float) -> NDArray[np.float64]:
    """Rotation ``t`` of the way from ``R0`` to ``R1`` (3×3, shortest arc)."""
    q0, q1 = _quat(R0), _quat(R1)
    d = float(np.dot(q0, q1))
    if d < 0:
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + t * (q1 - q0)
    else:
        th = math.acos(min(d, 1.0))
        q = (math.sin((1 - t) * th) * q0 + math.sin(t * th) * q1) / math.sin(th)
    return _rot(q / np.linalg.norm(q))


def _angle(R0: NDArray[np.float64], R1: NDArray[np.float64]) -> float:
    c = (np.trace(R0.T @ R1) - 1) / 2
    return float(math.acos(max(-1.0, min(1.0, c))))


def move_linear(
    robot: SimRobot,
    T_goal: NDArray[np.float64],
    *,
    speed: float,
    on_frame: Callable[[RobotState], None],
    angular_speed: float = 1.2,
    max_speed_fraction: float = 0.6,
) -> None:
    """Move the TCP from where it is to ``T_goal`` on a straight line (min-jerk), one IK per control period.

    The duration follows from ``speed`` (peak TCP speed, m/s) and ``angular_speed`` (rad/s), and is stretched
    until no joint exceeds ``max_speed_fraction`` of its speed limit.
    """
    plant = robot.plant
    q = robot.last_setpoint
    T0 = plant.fk(q)
    dist = float(np.linalg.norm(T_goal[:3, 3] - T0[:3, 3]))
    ang = _angle(T0[:3, :3], T_goal[:3, :3])
    duration = max(1.875 * dist / speed, 1.875 * ang / angular_speed, 0.2)
    n = max(1, math.ceil(duration / robot.period))
    vmax = plant.velocity_limits * robot.period
    for _attempt in range(4):
        path = _plan(robot, T0, T_goal, q, n)
        steps = np.abs(np.diff(np.vstack([q, *path]), axis=0)) / vmax
        ratio = float(steps.max())
        if ratio <= max_speed_fraction:
            break
        n = math.ceil(n * ratio / max_speed_fraction * 1.05)
    else:
        raise ExpertError(
            f"{robot}: no joint-speed-feasible timing for the move to {T_goal[:3, 3].round(4).tolist()}"
        )
    for q_next in path:
        robot.servo_joints(q_next)
        on_frame(robot.wait_state())


def _plan(
    robot: SimRobot,
    T0: NDArray[np.float64],
    T_goal: NDArray[np.float64],
    q: NDArray[np.float64],
    n: int,
    ik_period: float = 0.02,
) -> list[NDArray[np.float64]]:
    """Joint setpoints for ``n`` control periods along the straight min-jerk TCP line ``T0`` → ``T_goal``.

    IK is solved at knots every ``ik_period`` seconds (and at the end), starting at ``q``; the setpoints in
    between are interpolated linearly in joint space (the deviation from the line is far below 0.1 mm).
    """
    every = max(1, round(ik_period / robot.period))
    knots = sorted({*range(every, n, every), n})
    qs: dict[int, NDArray[np.float64]] = {0: q}
    prev = q
    for k in knots:
        s = min_jerk(k / n)
        T = np.eye(4)
        T[:3, 3] = T0[:3, 3] + (T_goal[:3, 3] - T0[:3, 3]) * s
        T[:3, :3] = slerp_matrix(T0[:3, :3], T_goal[:3, :3], s)
        q_next = robot.plant.ik(T, prev)
        if q_next is None:  # the local solver got stuck (joint limits): restart it, keep the nearest solution
            q_next = robot.plant.ik_global(T, prev, restarts=24, keep=6)
        if q_next is None:
            raise ExpertError(f"{robot}: IK failed at {T[:3, 3].round(4).tolist()} (step {k}/{n})")
        if np.max(np.abs(q_next - prev)) > 0.5:
            raise ExpertError(
                f"{robot}: IK branch jump of {np.max(np.abs(q_next - prev)):.2f} rad at step {k}/{n}"
            )
        qs[k] = q_next
        prev = q_next
    out: list[NDArray[np.float64]] = []
    lo = 0
    for k in knots:
        for i in range(lo + 1, k + 1):
            t = (i - lo) / (k - lo)
            out.append(qs[lo] + (qs[k] - qs[lo]) * t)
        lo = k
    return out


def move_joints(
    robot: SimRobot,
    q_goal: NDArray[np.float64],
    *,
    on_frame: Callable[[RobotState], None],
    speed_fraction: float = 0.4,
) -> None:
    """Min-jerk joint-space move to ``q_goal`` with every joint below ``speed_fraction`` of its limit."""
    q0 = robot.last_setpoint
    dq = np.asarray(q_goal, dtype=np.float64) - q0
    duration = max(1.875 * float(np.max(np.abs(dq) / (speed_fraction * robot.plant.velocity_limits))), 0.3)
    n = max(1, math.ceil(duration / robot.period))
    for k in range(1, n + 1):
        robot.servo_joints(q0 + dq * min_jerk(k / n))
        on_frame(robot.wait_state())


def hold(robot: SimRobot, seconds: float, on_frame: Callable[[RobotState], None]) -> None:
    """Keep the last setpoint for ``seconds`` (at least one period)."""
    for _ in range(max(1, round(seconds / robot.period))):
        on_frame(robot.wait_state())


def execute_keypose(
    robot: SimRobot, kp: Keypose, on_frame: Callable[[RobotState], None], *, gripper_timeout: float = 2.0
) -> None:
    """Go through ``kp.via`` to ``kp.T_base_tcp``, set the gripper, settle (``on_frame`` gets every frame)."""
    for T in (*kp.via, kp.T_base_tcp):
        T = np.asarray(T, dtype=np.float64)
        if kp.joint_space:
            q_goal = robot.plant.ik_global(T, robot.last_setpoint)
            if q_goal is None:
                raise ExpertError(f"{robot}: IK failed for the keypose at {T[:3, 3].round(4).tolist()}")
            move_joints(robot, q_goal, on_frame=on_frame)
        else:
            move_linear(robot, T, speed=kp.speed, on_frame=on_frame)
    g = robot.plant.gripper
    if kp.gripper_open != robot.read_state().gripper.is_open:
        robot.set_gripper(kp.gripper_open, force=None if kp.gripper_open else kp.gripper_force)
        t_end = robot.sim_time + gripper_timeout
        hold(robot, 0.05, on_frame)
        while g.is_moving:
            if robot.sim_time > t_end:
                raise ExpertError(f"{robot}: the gripper did not finish within {gripper_timeout} s")
            on_frame(robot.wait_state())
    hold(robot, kp.settle, on_frame)
