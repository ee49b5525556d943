"""IK: round trips, branch keeping, refusal of unreachable, singular and branch-switching targets."""

from __future__ import annotations

import math

import numpy as np
import pytest

from metadp_deploy.motion import IKError, PandaKinematics, URKinematics, kinematics_for, plan_linear
from metadp_deploy.motion.ik import UR3_DH, DHParameters, ur_closest_ik, ur_ik_candidates
from metadp_deploy.motion.rotations import pose_to_matrix, quat_from_rotvec

Q_UR = np.array([0.1, -1.2, 1.3, -1.5, -1.4, 0.3])
Q_PANDA = np.array([0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4])


def test_ur3_fk_matches_published_test_vector() -> None:
    k = URKinematics("ur3")
    np.testing.assert_allclose(k.forward(np.zeros(6))[:3], [-0.45690, -0.19425, 0.06655], atol=1e-5)


def test_ur3_round_trip_near_random_configurations(rng: np.random.Generator) -> None:
    k = URKinematics("ur3")
    n_ok = 0
    for _ in range(200):
        q = Q_UR + rng.uniform(-0.8, 0.8, 6)
        try:
            k._check_singular(q)
        except IKError:
            continue
        q_near = q + rng.uniform(-0.02, 0.02, 6)
        sol = k.solve(k.forward(q), q_near)
        np.testing.assert_allclose(sol, q, atol=1e-8)
        n_ok += 1
    assert n_ok > 100


def test_ur3_base_and_tool_transforms_are_applied() -> None:
    base = pose_to_matrix([0.1, -0.2, 0.05, *quat_from_rotvec([0, 0, math.pi])])
    tcp = pose_to_matrix([0, 0, 0.15, 0, 0, 0, 1.0])
    k = URKinematics("ur3", T_world_base=base, T_flange_tcp=tcp)
    plain = URKinematics("ur3")
    expected = base @ plain.forward_matrix(Q_UR) @ tcp
    np.testing.assert_allclose(k.forward_matrix(Q_UR), expected, atol=1e-12)
    np.testing.assert_allclose(k.solve(k.forward(Q_UR), Q_UR), Q_UR, atol=1e-8)


def test_ur3_with_tcp_from_state_recovers_tool_offset() -> None:
    tcp = pose_to_matrix([0.01, 0, 0.12, *quat_from_rotvec([0, 0, 0.4])])
    truth = URKinematics("ur3", T_flange_tcp=tcp)
    fitted = URKinematics("ur3").with_tcp_from_state(Q_UR, truth.forward(Q_UR))
    np.testing.assert_allclose(fitted.T_flange_tcp, tcp, atol=1e-9)


def test_ur3_unreachable_pose_is_refused() -> None:
    k = URKinematics("ur3")
    with pytest.raises(IKError, match="reach") as err:
        k.solve([2.0, 0.0, 0.3, 0, 0, 0, 1.0], Q_UR)
    assert err.value.reason == "unreachable"


def test_ur3_wrist_singular_target_is_refused() -> None:
    k = URKinematics("ur3")
    q = Q_UR.copy()
    q[4] = 0.01  # joints 4 and 6 aligned
    with pytest.raises(IKError) as err:
        k.solve(k.forward(q), Q_UR)
    assert err.value.reason in ("singular", "unreachable")


def test_ur3_branch_switch_is_refused() -> None:
    k = URKinematics("ur3", max_joint_step=10.0)
    # The same TCP pose reached with the elbow flipped: the solver must not jump to it.
    sols = list(ur_ik_candidates(k.dh, k.flange(Q_UR)))
    other = next(s for s in sols if np.sign(math.sin(s[2])) != np.sign(math.sin(Q_UR[2])))
    target = k.forward(Q_UR)
    # Starting from a configuration on the other branch, the closest solution is on that branch: fine.
    sol = k.solve(target, other)
    assert np.sign(math.sin(sol[2])) == np.sign(math.sin(other[2]))
    # Near the crossing, the solver keeps the elbow's sign rather than following the target's branch.
    q_a = Q_UR.copy()
    q_a[2] = 0.08
    q_b = Q_UR.copy()
    q_b[2] = -0.08
    assert k.solve(k.forward(q_b), q_a)[2] > 0
    # When the only solution within the joint limits lies on the other branch, it is refused.
    upper = np.array([2 * math.pi, 2 * math.pi, 1.0, 2 * math.pi, 2 * math.pi, 2 * math.pi])
    limited = URKinematics("ur3", max_joint_step=10.0, upper=upper)
    with pytest.raises(IKError, match="elbow") as err:
        limited.solve(target, Q_UR)
    assert err.value.reason == "branch_switch"


def test_ur3_joint_jump_is_refused() -> None:
    k = URKinematics("ur3", max_joint_step=0.1)
    q = Q_UR + 0.3
    with pytest.raises(IKError, match="joint") as err:
        k.solve(k.forward(q), Q_UR)
    assert err.value.reason == "joint_jump"


def test_ur3_follows_a_straight_line_without_branch_changes() -> None:
    k = URKinematics("ur3", max_joint_step=0.05)
    start = k.forward(Q_UR)
    goal = start.copy()
    goal[:3] += [0.05, -0.04, 0.06]
    traj = plan_linear(start, goal)
    q = Q_UR
    for t in np.arange(0.0, traj.duration, 0.008):
        q = k.solve(traj.sample(float(t)).pose, q)
    np.testing.assert_allclose(k.forward(q)[:3], traj.sample(traj.duration).position, atol=2e-3)


def test_panda_fk_home_flange() -> None:
    k = PandaKinematics()
    pose = k.forward(Q_PANDA)
    # Flange (link8) at the "ready" pose; the Franka Hand TCP sits 0.1034 m lower.
    np.testing.assert_allclose(pose[:3], [0.3069, 0.0, 0.4869 + 0.1034], atol=1e-3)


def test_panda_jacobian_matches_finite_differences() -> None:
    k = PandaKinematics(T_flange_tcp=pose_to_matrix([0, 0, 0.1034, 0, 0, 0, 1.0]))
    jac = k.jacobian(Q_PANDA)
    h = 1e-6
    for i in range(7):
        dq = np.zeros(7)
        dq[i] = h
        num = (k.forward_matrix(Q_PANDA + dq)[:3, 3] - k.forward_matrix(Q_PANDA - dq)[:3, 3]) / (2 * h)
        np.testing.assert_allclose(num, jac[:3, i], atol=1e-7)


def test_panda_round_trip_stays_near_current_joints(rng: np.random.Generator) -> None:
    k = kinematics_for("panda")
    for _ in range(10):
        q = Q_PANDA + rng.uniform(-0.05, 0.05, 7)
        sol = k.solve(k.forward(q), Q_PANDA)
        np.testing.assert_allclose(k.forward(sol), k.forward(q), atol=1e-5)
        assert np.max(np.abs(sol - Q_PANDA)) < 0.2


def test_panda_unreachable_and_singular_are_refused() -> None:
    k = PandaKinematics(max_iterations=30)
    with pytest.raises(IKError) as err:
        k.solve([1.5, 0.0, 0.3, 1.0, 0, 0, 0], Q_PANDA)
    assert err.value.reason in ("unreachable", "joint_jump")
    # A configuration where the 6x7 Jacobian loses rank (found by a seeded search; smallest singular value
    # 1e-4).
    singular = np.array(
        [-0.94666043, -1.30595928, 2.06468148, -0.40633838, 1.53673631, 2.5551234, 0.15509043]
    )
    assert np.linalg.svd(k.jacobian(singular), compute_uv=False)[-1] < 1e-3
    with pytest.raises(IKError, match="singular") as err:
        k.solve(k.forward(singular), singular)
    assert err.value.reason == "singular"


def test_bad_inputs_raise_value_errors() -> None:
    k = URKinematics("ur3")
    with pytest.raises(ValueError, match="q_near"):
        k.solve(k.forward(Q_UR), np.zeros(5))
    with pytest.raises(ValueError, match="pose"):
        k.solve(np.zeros(7), Q_UR)
    with pytest.raises(ValueError, match="model"):
        URKinematics("ur99")
    with pytest.raises(ValueError, match="T_flange_tcp"):
        URKinematics("ur3", T_flange_tcp=np.ones((4, 4)))


# ---- the one UR IK on a DH table --------------------------------------------------------------------------

CALIBRATED = UR3_DH.perturbed(
    d=[0.003, 0.002, -0.002, 0.003, -0.003, 0.002],
    a=[0.002, -0.003, 0.003, 0.002, -0.002, 0.002],
    alpha=[0.004, -0.003, 0.003, -0.004, 0.003, -0.002],
    theta=[0.003, -0.004, 0.003, 0.004, -0.002, 0.004],
)


@pytest.mark.parametrize("model", ["ur3", "ur3e", "ur5", "ur5e", "ur10", "ur10e"])
def test_nominal_tables_match_ur_analytic_ik(model: str) -> None:
    """The nominal tables are UR's: forward kinematics equal ur-analytic-ik's (an outside implementation)."""
    ur_analytic_ik = pytest.importorskip("ur_analytic_ik")
    dh = DHParameters.nominal(model)
    assert dh.has_nominal_structure
    rng = np.random.default_rng(3)
    for _ in range(10):
        q = rng.uniform(-math.pi, math.pi, 6)
        ref = np.asarray(getattr(ur_analytic_ik, model).forward_kinematics(*q))
        np.testing.assert_allclose(dh.forward(q), ref, atol=1e-12)


def test_closed_form_finds_every_configuration() -> None:
    """For random joints, one of the (up to 8) closed-form solutions is the joints themselves, and every
    solution reaches the pose."""
    rng = np.random.default_rng(4)
    for _ in range(300):
        q = rng.uniform(-math.pi, math.pi, 6)
        t = UR3_DH.forward(q)
        sols = ur_ik_candidates(UR3_DH, t)
        assert 1 <= len(sols) <= 8
        for s in sols:
            np.testing.assert_allclose(UR3_DH.forward(s), t, atol=1e-9)
        wrapped = np.abs((sols - q + math.pi) % (2 * math.pi) - math.pi).max(axis=1)
        assert wrapped.min() < 1e-7


def test_closest_ik_on_a_calibrated_table() -> None:
    """A calibrated table (no closed form): the closest solution is refined on the exact model to 1e-10."""
    rng = np.random.default_rng(5)
    lo, hi = -2 * math.pi * np.ones(6), 2 * math.pi * np.ones(6)
    assert not CALIBRATED.has_nominal_structure
    for _ in range(50):
        q = Q_UR + rng.uniform(-0.5, 0.5, 6)
        t = CALIBRATED.forward(q)
        sol = ur_closest_ik(CALIBRATED, t, q + 0.02, lo, hi)
        assert sol is not None
        np.testing.assert_allclose(sol, q, atol=1e-8)
        # the nominal table misses the same pose by millimetres
        nominal = ur_closest_ik(UR3_DH, t, q + 0.02, lo, hi)
        assert nominal is not None
        assert np.linalg.norm(CALIBRATED.forward(nominal)[:3, 3] - t[:3, 3]) > 1e-3


def test_urkinematics_on_a_calibrated_table() -> None:
    k = URKinematics("ur3", dh=CALIBRATED, T_flange_tcp=np.diag([1.0, 1.0, 1.0, 1.0]))
    pose = k.forward(Q_UR)
    np.testing.assert_allclose(k.forward(k.solve(pose, Q_UR + 0.01)), pose, atol=1e-9)
    fitted = k.with_tcp_from_state(Q_UR, pose)
    assert fitted.dh == CALIBRATED


def test_dh_table_validation() -> None:
    with pytest.raises(ValueError, match="DH d: expected 6 finite numbers"):
        DHParameters(d=(0.1, 0.0, 0.0, 0.1, 0.1, float("nan")), a=(0.0,) * 6)
    with pytest.raises(ValueError, match="DH a: expected 6"):
        DHParameters(d=(0.1,) * 6, a=(0.0,) * 5)
    with pytest.raises(ValueError, match="model"):
        DHParameters.nominal("ur99")
    with pytest.raises(TypeError, match="dh"):
        URKinematics("ur3", dh=(1, 2, 3))  # type: ignore[arg-type]
