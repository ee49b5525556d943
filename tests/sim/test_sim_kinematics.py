"""UR3 model: DH forward kinematics against the reference vectors, the generated URDF, analytic IK."""

from __future__ import annotations

import math

import numpy as np
import pytest

from metadp_deploy.sim import ur3_model

pytestmark = pytest.mark.sim


def _rotvec(R: np.ndarray) -> np.ndarray:
    angle = math.acos(max(-1.0, min(1.0, (np.trace(R) - 1) / 2)))
    if angle < 1e-12:
        return np.zeros(3)
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / (2 * math.sin(angle))
    return axis * angle


def test_dh_fk_matches_reference_vectors() -> None:
    T0 = ur3_model.dh_fk(np.zeros(6))
    np.testing.assert_allclose(T0[:3, 3], [-0.45690, -0.19425, 0.06655], atol=1e-9)
    np.testing.assert_allclose(_rotvec(T0[:3, :3]), [math.pi / 2, 0.0, 0.0], atol=1e-9)
    T1 = ur3_model.dh_fk(np.array([0.0, -math.pi / 2, 0.0, -math.pi / 2, 0.0, 0.0]))
    np.testing.assert_allclose(T1[:3, 3], [0.0, -0.19425, 0.69415], atol=1e-9)


def test_dh_fk_matches_ur_analytic_ik(rng: np.random.Generator) -> None:
    ur_analytic_ik = pytest.importorskip("ur_analytic_ik")
    for _ in range(20):
        q = rng.uniform(-math.pi, math.pi, 6)
        np.testing.assert_allclose(ur3_model.dh_fk(q), ur_analytic_ik.ur3.forward_kinematics(*q), atol=1e-12)


def test_dh_fk_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match=r"shape \(6,\)"):
        ur3_model.dh_fk(np.zeros(5))
    with pytest.raises(ValueError, match="finite"):
        ur3_model.dh_fk(np.array([0, 0, np.nan, 0, 0, 0]))


def test_shipped_urdf_is_the_generated_one() -> None:
    path = ur3_model.urdf_path()
    assert path.is_file(), path
    assert path.read_text() == ur3_model.build_urdf(), "regenerate sim/assets with ur3_model.build_urdf()"


def test_simulated_flange_matches_dh_model(rng: np.random.Generator) -> None:
    from metadp_deploy.sim.plant import UR3Plant
    from metadp_deploy.sim.world import SimWorld, pose_to_matrix

    with SimWorld() as world:
        arm = UR3Plant(world)
        configs = [np.zeros(6), np.array([0.0, -math.pi / 2, 0.0, -math.pi / 2, 0.0, 0.0])]
        configs += [rng.uniform(-math.pi, math.pi, 6) for _ in range(30)]
        for q in configs:
            arm.reset_joints(q)
            T_sim = pose_to_matrix(arm.flange_pose())
            T_dh = ur3_model.dh_fk(q)
            assert np.abs(T_sim[:3, 3] - T_dh[:3, 3]).max() < 1e-6
            assert np.abs(T_sim[:3, :3] - T_dh[:3, :3]).max() < 1e-6
            T_tcp = pose_to_matrix(arm.tcp_pose())
            assert np.abs(T_tcp[:3, 3] - arm.fk(q)[:3, 3]).max() < 1e-6


def test_a_calibrated_twin_arm_moves_with_its_own_dh_table(rng: np.random.Generator) -> None:
    """A UR3Plant built from a perturbed DH table (theta offsets and non-nominal twists included): the
    simulated link frames follow that table, and the plant's IK solves on it."""
    from metadp_deploy.motion.ik import UR3_DH
    from metadp_deploy.sim.plant import UR3_HOME, UR3Plant
    from metadp_deploy.sim.world import SimWorld, pose_to_matrix

    dh = UR3_DH.perturbed(
        d=[0.003, 0.002, -0.002, 0.003, -0.003, 0.002],
        a=[0.002, -0.003, 0.003, 0.002, -0.002, 0.002],
        alpha=[0.004, -0.003, 0.003, -0.004, 0.003, -0.002],
        theta=[0.003, -0.004, 0.003, 0.004, -0.002, 0.004],
    )
    with SimWorld() as world:
        arm = UR3Plant(world, dh=dh)
        for q in [np.zeros(6)] + [rng.uniform(-math.pi, math.pi, 6) for _ in range(10)]:
            arm.reset_joints(q)
            T_sim = pose_to_matrix(arm.flange_pose())
            T_dh = dh.forward(q)
            assert np.abs(T_sim[:3, 3] - T_dh[:3, 3]).max() < 1e-6
            assert np.abs(T_sim[:3, :3] - T_dh[:3, :3]).max() < 1e-6
            # and it is not the nominal arm
            assert np.abs(T_sim[:3, 3] - ur3_model.dh_fk(q)[:3, 3]).max() > 1e-3
        for _ in range(5):
            q = UR3_HOME + rng.uniform(-0.4, 0.4, 6)
            sol = arm.ik(arm.fk(q), q + 0.01)
            assert sol is not None
            np.testing.assert_allclose(sol, q, atol=1e-8)


def test_analytic_ik_round_trip(rng: np.random.Generator) -> None:
    from metadp_deploy.sim.plant import UR3_HOME, UR3Plant
    from metadp_deploy.sim.world import SimWorld

    with SimWorld() as world:
        arm = UR3Plant(world)
        for _ in range(20):
            q = UR3_HOME + rng.uniform(-0.4, 0.4, 6)
            sol = arm.ik(arm.fk(q), q + 0.01)
            assert sol is not None
            np.testing.assert_allclose(arm.fk(sol), arm.fk(q), atol=1e-9)
            np.testing.assert_allclose(sol, q, atol=1e-6)
        far = np.eye(4)
        far[:3, 3] = [2.0, 0.0, 0.0]
        assert arm.ik(far, UR3_HOME) is None


def test_importing_the_package_does_not_import_pybullet() -> None:
    import subprocess
    import sys

    code = "import sys, metadp_deploy.sim, metadp_deploy.sim.tasks; print('pybullet' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
