"""The driver core on the twin UR3 (lock-step): every refused target leaves the arm holding; e-stop; brake."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest

from metadp_deploy.motion import CartesianLimits
from metadp_deploy.runtime.driver import ArmNotReady, DriverConfig, DriverCore
from metadp_deploy.runtime.embedded import kinematics_for_robot
from metadp_deploy.runtime.messages import MotionStatus, MotionTarget, Sequencer
from metadp_deploy.runtime.safety import SafetyConfig

pytestmark = pytest.mark.sim


@pytest.fixture
def driver() -> Iterator[tuple[DriverCore, list[MotionStatus]]]:
    from metadp_deploy.sim.robots import SimUR3

    robot = SimUR3(realtime=True)  # wall-clock paced, like the real controller
    robot.connect()
    robot.wait_state()
    statuses: list[MotionStatus] = []
    cfg = DriverConfig(
        safety=SafetyConfig(
            workspace_lo=(-0.6, -0.6, 0.02),
            workspace_hi=(0.6, 0.6, 0.6),
            limits=CartesianLimits(linear_velocity=0.25),
            watched_roles=("controller",),
            watchdog_timeout=0.3,
        ),
        pace_idle=True,
    )
    core = DriverCore(robot, kinematics_for_robot(robot), cfg, on_status=statuses.append)
    core.heartbeat("controller")
    # The controller's heartbeat, until a test clears BEATING (as a killed or frozen controller would).
    BEATING.set()
    stop = threading.Event()

    def beat() -> None:
        while not stop.wait(0.05):
            if BEATING.is_set():
                core.heartbeat("controller")

    hb = threading.Thread(target=beat, daemon=True)
    hb.start()
    core.start()
    time.sleep(0.05)
    try:
        yield core, statuses
    finally:
        stop.set()
        hb.join()
        core.close()
        robot.disconnect()


BEATING = threading.Event()


SEQ = Sequencer("controller")


def _target(
    core: DriverCore,
    offset: tuple[float, float, float],
    *,
    target_id: int = 1,
    max_linear_velocity: float = 0.0,
) -> MotionTarget:
    pose = core.robot.read_state().tcp_pose.copy()
    pose[:3] += offset
    msg = MotionTarget(
        target_id=target_id, pose=pose, gripper_open=True, max_linear_velocity=max_linear_velocity
    )
    return SEQ.stamp(msg)


def _assert_holds(core: DriverCore) -> None:
    q0 = core.robot.read_state().q.copy()
    c0 = core.stats.cycles
    while core.stats.cycles < c0 + 20:
        time.sleep(0.01)
    np.testing.assert_allclose(core.robot.read_state().q, q0, atol=2e-4)


def test_valid_target_is_reached(driver: tuple[DriverCore, list[MotionStatus]]) -> None:
    core, statuses = driver
    tgt = _target(core, (0.03, -0.02, 0.04))
    assert core.submit(tgt).state == "accepted"
    assert core.wait_idle(10.0)
    arrived = [s for s in statuses if s.state == "arrived"]
    assert arrived and arrived[0].pose_error[0] < 1e-3
    np.testing.assert_allclose(core.robot.read_state().tcp_pose[:3], tgt.pose[:3], atol=1e-3)


def test_the_loop_streams_the_checked_path_and_solves_no_ik(
    driver: tuple[DriverCore, list[MotionStatus]],
) -> None:
    """The setpoints are the joint path the safety check solved at submit (exactly, sample for sample);
    the servo loop thread never calls the IK. The UR path is solved in one native call
    (``kin.solve_path``), which calls no per-sample ``kin.solve``."""
    core, statuses = driver
    solver_threads: list[str] = []
    solved_samples: list[int] = []
    sent: list[np.ndarray] = []
    solve, solve_path, servo = core.kin.solve, core.kin.solve_path, core.robot.servo_joints

    def counting_solve(pose: np.ndarray, q_near: np.ndarray) -> np.ndarray:
        solver_threads.append(threading.current_thread().name)
        return solve(pose, q_near)

    def counting_solve_path(poses: np.ndarray, q_start: np.ndarray, *, native: bool = True) -> np.ndarray:
        solver_threads.append(threading.current_thread().name)
        solved_samples.append(len(poses))
        return solve_path(poses, q_start, native=native)

    def recording_servo(q: np.ndarray) -> None:
        sent.append(np.array(q))
        servo(q)

    core.kin.solve = counting_solve  # type: ignore[method-assign]
    core.kin.solve_path = counting_solve_path  # type: ignore[method-assign]
    core.robot.servo_joints = recording_servo  # type: ignore[method-assign]
    try:
        assert core.submit(_target(core, (0.03, 0.02, -0.03))).state == "accepted"
        n_submit = len(solver_threads)
        path = None
        while path is None and not any(s.state == "arrived" for s in statuses):
            path = core.active_path
        assert core.wait_idle(10.0)
    finally:
        core.kin.solve = solve  # type: ignore[method-assign]
        core.kin.solve_path = solve_path  # type: ignore[method-assign]
        core.robot.servo_joints = servo  # type: ignore[method-assign]
    assert path is not None and n_submit == 1 and solved_samples == [len(path.times)] and len(path.times) > 10
    assert len(solver_threads) == n_submit, "the servo loop solved IK"
    assert "servo-loop" not in solver_threads
    # every path sample was sent, in order, and nothing else moved the arm
    moving = [q for q in sent if not np.array_equal(q, path.q_start)]
    first = next(i for i, q in enumerate(moving) if np.array_equal(q, path.qs[0]))
    np.testing.assert_array_equal(np.array(moving[first : first + len(path.qs)]), path.qs)
    assert all(np.array_equal(q, path.goal) for q in moving[first + len(path.qs) :])


@pytest.mark.parametrize(
    ("offset", "kwargs", "reason"),
    [
        ((0.0, 0.0, 0.5), {}, "workspace"),  # above the box
        ((0.0, 0.0, -0.3), {}, "workspace"),  # below the table plane
        ((0.0, 0.0, 0.0), {"max_linear_velocity": 1.0}, "speed"),  # faster than the configured limit
    ],
)
def test_refused_targets_leave_the_arm_holding(
    driver: tuple[DriverCore, list[MotionStatus]],
    offset: tuple[float, float, float],
    kwargs: dict[str, float],
    reason: str,
) -> None:
    core, _ = driver
    status = core.submit(_target(core, offset, max_linear_velocity=kwargs.get("max_linear_velocity", 0.0)))
    assert status.state == "refused"
    assert status.reason.startswith(reason)
    _assert_holds(core)
    assert core.stats.refused[reason] == 1


def test_unreachable_target_is_refused(driver: tuple[DriverCore, list[MotionStatus]]) -> None:
    core, _ = driver
    cfg = core.config.safety
    core.config = DriverConfig(
        safety=SafetyConfig(
            workspace_lo=(-2.0, -2.0, 0.0),
            workspace_hi=(2.0, 2.0, 2.0),
            watched_roles=cfg.watched_roles,
            watchdog_timeout=cfg.watchdog_timeout,
        ),
        pace_idle=True,
    )
    pose = core.robot.read_state().tcp_pose.copy()
    pose[:3] = [1.2, 0.0, 0.3]  # beyond the UR3's 0.5 m reach
    status = core.submit(SEQ.stamp(MotionTarget(target_id=2, pose=pose, gripper_open=True)))
    assert status.state == "refused"
    assert status.reason.startswith("ik")
    _assert_holds(core)


def test_stale_and_foreign_targets_are_refused(driver: tuple[DriverCore, list[MotionStatus]]) -> None:
    core, _ = driver
    stale = _target(core, (0.02, 0, 0))
    stale.stamp -= 5.0
    assert core.submit(stale).reason.startswith("stale")
    foreign = Sequencer("policy").stamp(MotionTarget(target_id=3, pose=stale.pose, gripper_open=True))
    assert core.submit(foreign).reason.startswith("sender")
    _assert_holds(core)


def test_watchdog_refuses_and_brakes(driver: tuple[DriverCore, list[MotionStatus]]) -> None:
    core, statuses = driver
    tgt = _target(core, (0.0, 0.15, 0.0), target_id=5)
    assert core.submit(tgt).state == "accepted"
    time.sleep(0.1)
    BEATING.clear()
    t_last = time.monotonic()  # no more heartbeats from here on
    deadline = t_last + 3.0
    while not any(s.state == "holding" for s in statuses) and time.monotonic() < deadline:
        time.sleep(0.005)
    hold = [s for s in statuses if s.state == "holding"]
    assert hold, "the arm did not hold when the controller's heartbeats stopped"
    assert time.monotonic() - t_last < core.config.safety.watchdog_timeout + 0.2
    assert core.wait_idle(3.0)
    final = core.robot.read_state().tcp_pose[:3]
    assert np.linalg.norm(final - tgt.pose[:3]) > 0.01, "the motion was completed despite the watchdog"
    assert core.arm.status.label == "holding"
    status = core.submit(_target(core, (0.01, 0, 0), target_id=6))
    assert status.state == "refused" and status.reason.startswith("state: holding:watchdog:"), status
    BEATING.set()
    time.sleep(0.15)
    assert core.submit(_target(core, (0.01, 0, 0), target_id=7)).state == "accepted"


def test_estop_stops_motion_and_latches(driver: tuple[DriverCore, list[MotionStatus]]) -> None:
    core, statuses = driver
    tgt = _target(core, (0.0, -0.15, 0.0), target_id=8)
    core.submit(tgt)
    while not any(s.state == "moving" for s in statuses):
        time.sleep(0.002)
    time.sleep(0.05)
    core.engage_estop("test")
    time.sleep(0.2)
    assert any(s.state == "estopped" for s in statuses)
    assert np.linalg.norm(core.robot.read_state().tcp_pose[:3] - tgt.pose[:3]) > 0.02
    assert core.submit(_target(core, (0.01, 0, 0), target_id=9)).reason.startswith("estop")
    assert core.mode == "estopped" and core.arm.status.label == "fault:estop"
    with pytest.raises(ArmNotReady, match="e-stop"):
        core.recover()  # not while the latch is engaged
    core.release_estop()
    # released, but never re-armed by itself: refused with the state until an explicit recovery
    st = core.submit(_target(core, (0.01, 0, 0), target_id=10))
    assert st.state == "refused" and st.reason.startswith("state: fault:estop"), st
    core.recover()
    assert core.arm.status.label == "idle"
    assert core.submit(_target(core, (0.01, 0, 0), target_id=10)).state == "accepted"
    assert core.wait_idle(10.0)


def test_target_needing_too_much_joint_acceleration_is_refused(
    driver: tuple[DriverCore, list[MotionStatus]],
) -> None:
    core, _ = driver
    safety = core.config.safety
    core.config = DriverConfig(
        safety=SafetyConfig(
            workspace_lo=safety.workspace_lo,
            workspace_hi=safety.workspace_hi,
            watched_roles=safety.watched_roles,
            max_joint_acceleration=0.05,  # far below what any 5 cm keypose motion needs
        )
    )
    status = core.submit(_target(core, (0.05, 0.0, 0.0), target_id=11))
    assert status.state == "refused"
    assert status.reason.startswith("joint_acceleration")
    _assert_holds(core)


def test_blocked_arm_holds_on_tracking_error(driver: tuple[DriverCore, list[MotionStatus]]) -> None:
    core, statuses = driver
    robot = core.robot
    tcp = robot.read_state().tcp_pose
    # A static wall 6 cm to the side of the gripper, in the way of a 20 cm move.
    wall = tcp.copy()
    wall[1] += 0.06 + 0.05
    wall[3:] = [0, 0, 0, 1]
    robot.world.add_box((0.2, 0.05, 0.3), wall)  # type: ignore[attr-defined]
    status = core.submit(_target(core, (0.0, 0.2, 0.0), target_id=12))
    assert status.state == "accepted"
    assert core.wait_idle(10.0)
    final = [s for s in statuses if s.target_id == 12][-1]
    assert final.state == "fault", final
    assert final.reason.startswith("fault:tracking: tracking error")
    assert core.arm.status.label == "fault:tracking"
    refused = core.submit(_target(core, (0.0, -0.02, 0.0), target_id=13))
    assert refused.state == "refused" and "fault:tracking" in refused.reason
    time.sleep(0.3)  # the arm relaxes out of the contact, then stays
    core.recover()
    assert core.arm.status.label == "idle"
    _assert_holds(core)
    assert np.linalg.norm(robot.read_state().tcp_pose[:3] - tcp[:3]) < 0.15  # it never reached the far side
