"""The native UR path IK (``URKinematics.solve_path``, crate ``urstream``) against the Python reference loop.

Same solutions to 1e-12 rad on random reachable straight lines (nominal and calibrated tables, base and tool
transforms, 125 and 500 Hz), and the same failure (reason, sample index, message) on paths that leave the
reach, cross a joint limit, pass a wrist / elbow / shoulder singularity, flip a branch or jump.
"""

from __future__ import annotations

import itertools
import math
import threading
import time
from collections.abc import Callable

import numpy as np
import pytest

from metadp_deploy.motion import CartesianLimits, IKError, PandaKinematics, URKinematics, plan_linear
from metadp_deploy.motion.ik import UR3_DH, DHParameters
from metadp_deploy.motion.rotations import pose_to_matrix, quat_from_rotvec, quat_multiply
from metadp_deploy.runtime.safety import joint_path

Q_UR = np.array([0.1, -1.2, 1.3, -1.5, -1.4, 0.3])
#: A factory-calibration-like table: millimetres and milliradians off the nominal UR3.
CALIBRATED = UR3_DH.perturbed(
    d=[0.0004, 0.0021, -0.0013, 0.0008, -0.0006, 0.0003],
    a=[0.0011, -0.0015, 0.0009, 0.0005, -0.0004, 0.0002],
    alpha=[0.0012, -0.0008, 0.0006, 0.002, -0.0011, 0.0],
    theta=[0.0007, -0.0012, -0.003, 0.0015, 0.0009, 0.001],
)
BASE = pose_to_matrix([0.1, -0.2, 0.05, *quat_from_rotvec([0.02, -0.01, math.pi / 3])])
TOOL = pose_to_matrix([0.01, -0.005, 0.12, *quat_from_rotvec([0.0, 0.0, 0.4])])

Outcome = tuple[np.ndarray | None, tuple[str, int | None, str] | None]


def _outcome(solve: Callable[[], np.ndarray]) -> Outcome:
    try:
        return solve(), None
    except IKError as exc:
        return None, (exc.reason, exc.index, str(exc))


def _both(kin: URKinematics, poses: np.ndarray, q0: np.ndarray) -> tuple[Outcome, Outcome]:
    return (
        _outcome(lambda: kin.solve_path(poses, q0, native=False)),
        _outcome(lambda: kin.solve_path(poses, q0, native=True)),
    )


def _assert_same(ref: Outcome, nat: Outcome) -> None:
    assert ref[1] == nat[1], f"python {ref[1]} native {nat[1]}"
    if ref[0] is not None:
        assert nat[0] is not None and nat[0].shape == ref[0].shape
        np.testing.assert_allclose(nat[0], ref[0], rtol=0, atol=1e-12)


def _joint_line(kin: URKinematics, qa: np.ndarray, qb: np.ndarray, n: int, power: float = 1.0) -> np.ndarray:
    """TCP poses ``(n, 7)`` of the joint-space line ``qa → qb`` (samples at ``(k / n) ** power``)."""
    s = (np.arange(1, n + 1) / n) ** power
    return np.array([kin.forward(qa + si * (qb - qa)) for si in s])


def _kinematics(table: str, frames: bool, **kwargs: object) -> URKinematics:
    dh = {"nominal": UR3_DH, "calibrated": CALIBRATED}[table]
    if frames:
        return URKinematics("ur3", dh=dh, T_world_base=BASE, T_flange_tcp=TOOL, **kwargs)  # type: ignore[arg-type]
    return URKinematics("ur3", dh=dh, **kwargs)  # type: ignore[arg-type]


@pytest.mark.parametrize("frames", [False, True], ids=["no-frames", "base+tool"])
@pytest.mark.parametrize("table", ["nominal", "calibrated"])
def test_native_path_equals_the_python_loop_on_random_straight_lines(table: str, frames: bool) -> None:
    rng = np.random.default_rng(17 + 2 * frames + (table == "calibrated"))
    kin = _kinematics(table, frames)
    solved = 0
    for case in range(10):
        q0 = Q_UR + rng.uniform(-0.5, 0.5, 6)
        start = kin.forward(q0)
        goal = start.copy()
        direction = rng.normal(size=3)
        goal[:3] += direction / np.linalg.norm(direction) * rng.uniform(0.01, 0.15)
        goal[3:] = quat_from_rotvec(rng.normal(size=3) * 0.15)
        goal[3:] = quat_multiply(start[3:], goal[3:])
        traj = plan_linear(start, goal, CartesianLimits())
        period = 0.002 if case % 3 == 0 else 0.008
        ref = _outcome(lambda t=traj, q=q0, p=period: joint_path(t, kin, q, p, native=False).qs)
        nat = _outcome(lambda t=traj, q=q0, p=period: joint_path(t, kin, q, p, native=True).qs)
        _assert_same(ref, nat)
        solved += ref[1] is None
    assert solved >= 7, f"only {solved} of 10 random lines were reachable: the test checks too little"


def test_native_path_is_exactly_the_python_loop_on_the_same_poses() -> None:
    """On identical poses the port is operation for operation: the nominal table agrees to the bit."""
    kin = URKinematics("ur3")
    qb = Q_UR + np.array([0.3, -0.2, 0.25, 0.2, -0.3, 0.5])
    poses = _joint_line(kin, Q_UR, qb, 40)
    ref, nat = _both(kin, poses, Q_UR)
    assert ref[1] is None and nat[0] is not None and ref[0] is not None
    assert np.max(np.abs(nat[0] - ref[0])) <= 4e-16


@pytest.mark.parametrize("table", ["nominal", "calibrated"])
def test_path_wrapping_around_the_joint_range_keeps_the_2pi_shift(table: str) -> None:
    """From joints beyond ±π the solutions stay 2π-shifted next to them (not wrapped back into [-π, π))."""
    kin = _kinematics(table, frames=False)
    q0 = Q_UR + np.array([-2 * math.pi, 2 * math.pi, 0.0, 2 * math.pi, 0.0, -2 * math.pi])
    qb = q0 + np.array([0.4, 0.3, -0.2, 0.3, 0.2, 0.6])
    ref, nat = _both(kin, _joint_line(kin, q0, qb, 30), q0)
    _assert_same(ref, nat)
    assert nat[0] is not None, nat[1]
    np.testing.assert_allclose(nat[0][-1], qb, atol=1e-6)


@pytest.mark.parametrize("frames", [False, True], ids=["no-frames", "base+tool"])
@pytest.mark.parametrize("table", ["nominal", "calibrated"])
def test_coarse_steps_take_the_local_newton_solve_like_python(table: str, frames: bool) -> None:
    """Steps above ``IK_BRANCH_CHECK`` (0.1 rad): each sample also tries a Newton solve from the previous
    joints and keeps it when it is closer, which moves the result by up to Newton's tolerance."""
    kin = _kinematics(table, frames, max_joint_step=0.6)
    qa = Q_UR.copy()
    qa[4] = -0.3
    qb = qa + np.array([0.8, 0.0, 0.0, 1.5, 0.0, -1.5])
    ref, nat = _both(kin, _joint_line(kin, qa, qb, 8), qa)
    assert ref[1] is None
    _assert_same(ref, nat)


def _failure(kin: URKinematics, poses: np.ndarray, q0: np.ndarray, reason: str, words: str) -> int:
    ref, nat = _both(kin, poses, q0)
    _assert_same(ref, nat)
    assert ref[1] is not None, "the path was expected to fail"
    got, index, message = ref[1]
    assert got == reason and words in message, message
    assert index is not None and message.startswith(f"sample {index}: ")
    return index


@pytest.mark.parametrize("table", ["nominal", "calibrated"])
def test_leaving_the_reach_fails_on_the_same_sample(table: str) -> None:
    kin = _kinematics(table, frames=False)
    p0 = kin.forward(Q_UR)
    out = np.array([p0[0], p0[1], 0.0])
    poses = np.array([np.r_[p0[:3] + s * out, p0[3:]] for s in np.linspace(0.05, 1.0, 20)])
    assert _failure(kin, poses, Q_UR, "unreachable", "reach") > 0


@pytest.mark.parametrize("table", ["nominal", "calibrated"])
def test_a_straight_line_out_of_reach_fails_on_the_same_sample(table: str) -> None:
    """At the servo period the line runs into the stretched elbow before it leaves the reach."""
    kin = _kinematics(table, frames=False)
    start = kin.forward(Q_UR)
    goal = start.copy()
    goal[:2] *= 1.9
    traj = plan_linear(start, goal, CartesianLimits())
    ref = _outcome(lambda: joint_path(traj, kin, Q_UR, 0.008, native=False).qs)
    nat = _outcome(lambda: joint_path(traj, kin, Q_UR, 0.008, native=True).qs)
    _assert_same(ref, nat)
    assert ref[1] is not None and ref[1][1] is not None and ref[1][1] > 10


@pytest.mark.parametrize("table", ["nominal", "calibrated"])
def test_crossing_a_joint_limit_fails_on_the_same_sample(table: str) -> None:
    kin = _kinematics(table, frames=False, lower=Q_UR - 0.3, upper=Q_UR + 0.3)
    qb = Q_UR.copy()
    qb[0] += 0.5
    assert _failure(kin, _joint_line(kin, Q_UR, qb, 30), Q_UR, "joint_limits", "limits") > 0


@pytest.mark.parametrize("table", ["nominal", "calibrated"])
@pytest.mark.parametrize(
    ("joint", "end", "words"), [(4, 0.4, "wrist"), (2, -0.3, "elbow")], ids=["wrist", "elbow"]
)
def test_passing_a_singularity_fails_on_the_same_sample(
    table: str, joint: int, end: float, words: str
) -> None:
    kin = _kinematics(table, frames=True)
    qb = Q_UR.copy()
    qb[joint] = end
    assert _failure(kin, _joint_line(kin, Q_UR, qb, 60), Q_UR, "singular", words) > 0


@pytest.mark.parametrize("table", ["nominal", "calibrated"])
def test_the_wrist_is_checked_before_the_elbow(table: str) -> None:
    """Both enter their singular band on the same sample: the wrist is reported, as in Python."""
    kin = _kinematics(table, frames=False)
    qa = Q_UR.copy()
    qa[2], qa[4] = 0.6, -0.6
    qb = qa.copy()
    qb[2], qb[4] = -0.3, 0.3
    assert _failure(kin, _joint_line(kin, qa, qb, 30), qa, "singular", "wrist") > 0


@pytest.mark.parametrize("table", ["nominal", "calibrated"])
def test_the_shoulder_singularity_fails_on_the_same_sample(table: str) -> None:
    """The wrist centre of a UR3 never comes closer to the base axis than d4 (112 mm); a threshold above
    that exercises the check."""
    kin = _kinematics(table, frames=False, shoulder_singularity=0.15)
    p0 = kin.forward(Q_UR)
    poses = np.array([np.r_[p0[0] * f, p0[1] * f, p0[2], p0[3:]] for f in np.linspace(1.0, 0.0, 40)])
    assert _failure(kin, poses, Q_UR, "singular", "shoulder") > 0


@pytest.mark.parametrize("table", ["nominal", "calibrated"])
def test_a_branch_flip_fails_on_the_same_sample(table: str) -> None:
    """The elbow's own branch runs out of its limit: the closest solution left is the other branch."""
    upper = np.array([2 * math.pi, 2 * math.pi, 1.0, 2 * math.pi, 2 * math.pi, 2 * math.pi])
    kin = _kinematics(table, frames=False, max_joint_step=10.0, upper=upper)
    qa = Q_UR.copy()
    qa[2] = 0.8
    qb = Q_UR.copy()
    qb[2] = 1.3
    assert _failure(kin, _joint_line(kin, qa, qb, 30), qa, "branch_switch", "elbow") > 0


@pytest.mark.parametrize("table", ["nominal", "calibrated"])
def test_a_joint_jump_fails_on_the_same_sample(table: str) -> None:
    kin = _kinematics(table, frames=True, max_joint_step=0.05)
    # samples at (k / n)^2: the steps grow along the path until one is over the limit
    assert _failure(kin, _joint_line(kin, Q_UR, Q_UR + 0.9, 30, power=2.0), Q_UR, "joint_jump", "joint") > 5


def test_the_first_sample_is_solved_from_q_start() -> None:
    kin = URKinematics("ur3", max_joint_step=0.1)
    poses = kin.forward(Q_UR + 0.3)[None]
    assert _failure(kin, poses, Q_UR, "joint_jump", "joint") == 0
    ref, nat = _both(kin, np.empty((0, 7)), Q_UR)
    assert ref[0] is not None and nat[0] is not None and nat[0].shape == ref[0].shape == (0, 6)


def test_the_driver_refusal_names_the_sample() -> None:
    from metadp_deploy.runtime.messages import MotionTarget
    from metadp_deploy.runtime.safety import SafetyConfig, TargetRefused, check_target

    kin = URKinematics("ur3")
    start = kin.forward(Q_UR)
    goal = start.copy()
    goal[:2] *= 1.9
    target = MotionTarget(target_id=1, pose=goal, gripper_open=True, stamp=100.0, sender="controller")
    with pytest.raises(TargetRefused, match=r"not reachable along the straight line: sample \d+: ") as err:
        check_target(
            target,
            config=SafetyConfig(workspace_lo=(-2, -2, -1), workspace_hi=(2, 2, 2)),
            kin=kin,
            q_now=Q_UR,
            tcp_now=start,
            joint_velocity_limits=np.full(6, 3.0),
            period=0.008,
            now=100.0,
        )
    assert err.value.reason == "ik"


def test_malformed_input_is_a_value_error() -> None:
    kin = URKinematics("ur3")
    good = kin.forward(Q_UR)[None]
    nan_pose = good.copy()
    nan_pose[0, 2] = math.nan
    for native in (True, False):
        with pytest.raises(ValueError, match=r"poses: expected shape \(n, 7\)"):
            kin.solve_path(good[0], Q_UR, native=native)
        with pytest.raises(ValueError, match=r"poses: expected shape \(n, 7\)"):
            kin.solve_path(good[:, :6], Q_UR, native=native)
        with pytest.raises(ValueError, match="poses: sample 1 contains NaN"):
            kin.solve_path(np.vstack([good, nan_pose]), Q_UR, native=native)
        with pytest.raises(ValueError, match="q_start"):
            kin.solve_path(good, Q_UR[:5], native=native)
        with pytest.raises(ValueError, match="q_start"):
            kin.solve_path(good, np.full(6, math.nan), native=native)
        bad_quat = good.copy()
        bad_quat[0, 3:] *= 1.5
        with pytest.raises(ValueError, match="quaternion norm"):
            kin.solve_path(bad_quat, Q_UR, native=native)


def test_the_raw_binding_checks_its_arguments() -> None:
    from metadp_deploy import _pointproc

    kin = URKinematics("ur3")
    args: dict[str, object] = {
        "dh": np.array([UR3_DH.d, UR3_DH.a, UR3_DH.alpha, UR3_DH.theta]),
        "lower": kin.lower,
        "upper": kin.upper,
        "max_joint_step": 0.5,
        "wrist_singularity": 0.05,
        "elbow_singularity": 0.05,
        "shoulder_singularity": 0.03,
        "t_base_world": np.eye(4),
        "t_tcp_flange": np.eye(4),
    }
    poses = kin.forward(Q_UR)[None]
    qs, failure = _pointproc.ur_ik_path(poses, Q_UR, **args)  # type: ignore[arg-type]
    assert failure is None and qs.shape == (1, 6)
    nan = poses.copy()
    nan[0, 0] = math.nan
    with pytest.raises(ValueError, match="sample 0 has a NaN"):
        _pointproc.ur_ik_path(nan, Q_UR, **args)  # type: ignore[arg-type]
    for key, bad, words in [
        ("dh", np.zeros((3, 6)), "dh: expected shape"),
        ("t_base_world", np.eye(3), "t_base_world: expected shape"),
        ("t_tcp_flange", np.full((4, 4), math.nan), "T_tcp_flange"),
        ("lower", np.zeros(5), "lower: expected 6"),
        ("max_joint_step", -1.0, "max_joint_step"),
        ("wrist_singularity", math.nan, "wrist_singularity"),
    ]:
        with pytest.raises(ValueError, match=words):
            _pointproc.ur_ik_path(poses, Q_UR, **{**args, key: bad})  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"poses: expected shape \(n, 7\)"):
        _pointproc.ur_ik_path(poses[:, :6].copy(), Q_UR, **args)  # type: ignore[arg-type]


def test_a_build_without_the_native_ik_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    from metadp_deploy import _pointproc

    kin = URKinematics("ur3")
    start = kin.forward(Q_UR)
    goal = start.copy()
    goal[2] += 0.03
    traj = plan_linear(start, goal)
    monkeypatch.delattr(_pointproc, "ur_ik_path")
    with pytest.raises(RuntimeError, match=r"no ur_ik_path.*native=False"):
        joint_path(traj, kin, Q_UR, 0.008)
    assert joint_path(traj, kin, Q_UR, 0.008, native=False).qs.shape[1] == 6


def test_panda_keeps_the_python_loop() -> None:
    kin = PandaKinematics()
    q0 = np.array([0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4])
    start = kin.forward(q0)
    goal = start.copy()
    goal[:3] += (0.02, -0.01, 0.02)
    traj = plan_linear(start, goal)
    a = joint_path(traj, kin, q0, 0.008)
    b = joint_path(traj, kin, q0, 0.008, native=False)
    np.testing.assert_allclose(a.qs, b.qs, atol=1e-9)


def test_a_long_path_releases_the_gil() -> None:
    """A Python thread keeps ticking while a long path is solved (up to three tries on a loaded host)."""
    kin = URKinematics("ur3", dh=CALIBRATED)
    qb = Q_UR + np.array([0.3, -0.2, 0.25, 0.2, -0.3, 0.5])
    poses = np.repeat(_joint_line(kin, Q_UR, qb, 50), 400, axis=0)  # 20 000 samples, most of them repeats
    kin.solve_path(poses[:10], Q_UR)
    seen = []
    for _ in range(3):
        ticks: list[float] = []
        done = threading.Event()

        def tick(ticks: list[float] = ticks, done: threading.Event = done) -> None:
            while not done.is_set():
                ticks.append(time.perf_counter())
                time.sleep(0.0005)

        thread = threading.Thread(target=tick)
        thread.start()
        time.sleep(0.01)
        t0 = time.perf_counter()
        kin.solve_path(poses, Q_UR)
        t1 = time.perf_counter()
        done.set()
        thread.join()
        inside = [t for t in ticks if t0 <= t <= t1]
        edges = [t0, *inside, t1]
        pause = max(b - a for a, b in itertools.pairwise(edges))
        call = t1 - t0
        assert call > 0.02, f"the call is too short ({call * 1e3:.1f} ms) to tell"
        seen.append((round(pause * 1e3, 1), round(call * 1e3, 1)))
        if pause < 0.25 * call:
            return
    raise AssertionError(f"the GIL looks held: (longest pause, call) ms per try: {seen}")


def test_perturbed_tables_are_not_nominal() -> None:
    assert UR3_DH.has_nominal_structure and not CALIBRATED.has_nominal_structure
    assert isinstance(CALIBRATED, DHParameters)
