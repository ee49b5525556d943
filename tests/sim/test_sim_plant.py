"""Plants: command validation, tracking, gripper status, grasp stability, physics speed."""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from metadp_deploy.sim.expert import min_jerk, top_down
from metadp_deploy.sim.plant import (
    PANDA_HOME,
    UR3_HOME,
    ArmPlant,
    ObjectStatus,
    PandaPlant,
    PlantCommandError,
    UR3Plant,
)
from metadp_deploy.sim.world import SimWorld, pose_to_matrix

pytestmark = pytest.mark.sim


@pytest.fixture
def world() -> Iterator[SimWorld]:
    w = SimWorld()
    w.add_table()
    yield w
    w.close()


def test_bad_commands_are_refused_and_the_plant_keeps_running(world: SimWorld) -> None:
    arm = UR3Plant(world)
    q0 = arm.joint_positions()
    bad: list[tuple[Any, str]] = [
        (np.zeros(5), r"shape \(6,\)"),
        (np.array([0, 0, np.nan, 0, 0, 0]), "NaN"),
        (np.array([0, 0, 4.0, 0, 0, 0]), "joint 2 target 4.0000 rad is outside"),
        ("abc", "expected 6 numbers"),
    ]
    for q, msg in bad:
        with pytest.raises(PlantCommandError, match=msg):
            arm.set_joint_position_target(q)
    with pytest.raises(PlantCommandError, match=r"joint 0 speed 5\.0000 rad/s exceeds"):
        arm.set_joint_velocity_target(np.array([5.0, 0, 0, 0, 0, 0]))
    with pytest.raises(PlantCommandError, match="gripper width"):
        arm.gripper.command(0.2)
    with pytest.raises(PlantCommandError, match="gripper force"):
        arm.gripper.command(0.01, force=1000.0)
    with pytest.raises(PlantCommandError, match="gripper position"):
        arm.gripper.command_robotiq(256)
    with pytest.raises(PlantCommandError, match="gripper speed"):
        arm.gripper.command_robotiq(0, speed=-1)
    with pytest.raises(ValueError, match="whole multiple"):
        arm.step(0.003)
    for _ in range(20):
        arm.step(0.008)
    np.testing.assert_allclose(arm.joint_positions(), q0, atol=1e-4)  # still holding, still stepping


def test_position_servo_tracks_a_stream(world: SimWorld) -> None:
    arm = UR3Plant(world)
    errs = []
    for k in range(250):
        q = UR3_HOME + 0.2 * math.sin(2 * math.pi * 0.5 * k * 0.008) * np.ones(6)
        arm.set_joint_position_target(q)
        arm.step(0.008)
        errs.append(np.abs(arm.joint_positions() - q).max())
    assert max(errs) < 5e-3
    for _ in range(50):
        arm.set_joint_position_target(q)
        arm.step(0.008)
    np.testing.assert_allclose(arm.joint_positions(), q, atol=1e-4)


def test_velocity_control_moves_and_stops_at_limits(world: SimWorld) -> None:
    arm = UR3Plant(world)
    q0 = arm.joint_positions()
    arm.set_joint_velocity_target(np.array([0.5, 0, 0, 0, 0, 0]))
    for _ in range(125):
        arm.step(0.008)
    assert arm.joint_positions()[0] - q0[0] == pytest.approx(0.5, abs=0.03)
    arm.hold()
    q1 = arm.joint_positions()
    for _ in range(50):
        arm.step(0.008)
    np.testing.assert_allclose(arm.joint_positions(), q1, atol=2e-3)


def _move(
    arm: ArmPlant, T_goal: np.ndarray, seconds: float, dt: float, q: np.ndarray
) -> tuple[np.ndarray, float]:
    T0 = arm.fk(q)
    n = round(seconds / dt)
    vmax = 0.0
    for k in range(1, n + 1):
        T = T_goal.copy()
        T[:3, 3] = T0[:3, 3] + (T_goal[:3, 3] - T0[:3, 3]) * min_jerk(k / n)
        sol = arm.ik(T, q)
        assert sol is not None
        q = sol
        arm.set_joint_position_target(q)
        arm.step(dt)
        vmax = max(vmax, float(np.linalg.norm(arm.tcp_velocity()[:3])))
    for _ in range(20):
        arm.set_joint_position_target(q)
        arm.step(dt)
    return q, vmax


@pytest.mark.parametrize("which", ["ur3", "panda"])
def test_grasp_holds_in_a_half_metre_per_second_move(world: SimWorld, which: str) -> None:
    if which == "ur3":
        arm: ArmPlant = UR3Plant(world)
        c, dt, force = np.array([-0.32, -0.12]), 0.008, 60.0
        obj = world.add_cylinder(0.015, 0.08, (*c, 0.04, 0, 0, 0, 1), mass=0.1)
        z_grasp = 0.055
    else:
        arm = PandaPlant(world)
        c, dt, force = np.array([0.5, -0.15]), 0.004, 40.0
        obj = world.add_box((0.02, 0.02, 0.02), (*c, 0.02, 0, 0, 0, 1), mass=0.1)
        z_grasp = 0.02
    q = arm.joint_positions()
    q, _ = _move(arm, top_down((*c, 0.15), 0.0), 1.2, dt, q)
    q, _ = _move(arm, top_down((*c, z_grasp), 0.0), 1.0, dt, q)
    arm.gripper.close(force=force)
    for _ in range(round(1.0 / dt)):
        arm.set_joint_position_target(q)
        arm.step(dt)
    assert arm.gripper.object_detected
    assert arm.gripper.status == ObjectStatus.STOPPED_CLOSING
    q, _ = _move(arm, top_down((*c, 0.2), 0.0), 1.0, dt, q)
    rel0 = np.linalg.inv(pose_to_matrix(arm.tcp_pose())) @ pose_to_matrix(world.body_pose(obj))
    # 0.3 m straight line, min-jerk: peak speed 1.875 * 0.3 / 1.125 = 0.5 m/s
    q, vmax = _move(arm, top_down((c[0], c[1] + 0.3, 0.2), 0.0), 1.125, dt, q)
    rel1 = np.linalg.inv(pose_to_matrix(arm.tcp_pose())) @ pose_to_matrix(world.body_pose(obj))
    assert vmax >= 0.48
    assert np.linalg.norm(rel1[:3, 3] - rel0[:3, 3]) < 1e-3  # slipped less than 1 mm
    assert np.abs(rel1[:3, :3] - rel0[:3, :3]).max() < 0.01


def test_gripper_reaches_target_without_object(world: SimWorld) -> None:
    arm = PandaPlant(world)
    arm.gripper.command(0.03, speed=0.1)
    assert arm.gripper.status == ObjectStatus.MOVING
    for _ in range(200):
        arm.step(0.004)
    assert arm.gripper.width == pytest.approx(0.03, abs=1e-3)
    assert int(arm.gripper.status) == ObjectStatus.AT_TARGET
    assert not arm.gripper.object_detected
    arm.gripper.command_robotiq(0)  # robotiq semantics on the Panda hand too: 0 = fully open
    for _ in range(200):
        arm.step(0.004)
    assert arm.gripper.robotiq_position == 0


def test_panda_ik_round_trip(world: SimWorld, rng: np.random.Generator) -> None:
    arm = PandaPlant(world)
    for _ in range(5):
        q = np.clip(PANDA_HOME + rng.uniform(-0.3, 0.3, 7), arm.lower, arm.upper)
        sol = arm.ik(arm.fk(q), PANDA_HOME)
        assert sol is not None
        assert np.linalg.norm(arm.fk(sol)[:3, 3] - arm.fk(q)[:3, 3]) < 2e-4
        assert np.all(sol >= arm.lower) and np.all(sol <= arm.upper)


def test_physics_step_faster_than_real_time_at_500hz(world: SimWorld) -> None:
    UR3Plant(world)
    world.step()
    batches = []
    for _ in range(5):  # the best of 5 batches: robust to the shared machine's load spikes
        t0 = time.perf_counter()
        for _ in range(100):
            world.step(0.002)
        batches.append((time.perf_counter() - t0) / 100)
    per_step = min(batches)
    assert per_step < 0.002, f"{per_step * 1e3:.3f} ms per 2 ms physics step"
