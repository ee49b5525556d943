"""``peg-insertion`` (UR3): the paper's real-world task.

A 30 mm cylinder (80 mm long) stands on the table; a fixture with a 35 mm round hole (2.5 mm clearance per
side, 35 mm deep) is fixed to the table. The expert: pre-grasp above the peg, grasp, raise, pre-release
above the hole, release (lower into the hole and open). Success: the peg stands in the hole, its axis within
4 mm of the hole axis, its bottom less than 15 mm above the hole's floor, and the gripper open.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence

import numpy as np
from numpy.typing import ArrayLike

from metadp_deploy.sim.diagnosis import Diagnosis, diagnose_insertion, insertion_truth
from metadp_deploy.sim.expert import Keypose, top_down
from metadp_deploy.sim.tasks.base import Task, tilt, yaw_quat
from metadp_deploy.sim.world import pose_to_matrix

__all__ = ["PegInsertion"]

PEG_RADIUS = 0.015
PEG_LENGTH = 0.08
PEG_MASS = 0.05
HOLE_RADIUS = PEG_RADIUS + 0.0025
HOLE_FLOOR = 0.005  # thickness of the fixture's bottom plate
FIXTURE_HEIGHT = 0.04
WALL = 0.02
SEGMENTS = 12  # PyBullet crashes on visual shape arrays of more than 16 shapes
SAFE_Z = 0.19  # transfer height of the TCP
GRASP_BELOW_TOP = 0.015  # TCP this far below the peg's top when grasping


class PegInsertion(Task):
    """Grasp the cylinder and insert it into the hole (UR3, 5 keyposes)."""

    name = "peg-insertion"
    robot = "ur3"
    grasp_labels = ("pre-grasp", "grasp")
    num_variations = 1
    workspace_center = (-0.3, 0.0, 0.03)
    region_low = (-0.38, -0.14)
    region_high = (-0.23, 0.14)

    def _build(self, rng: np.random.Generator, overrides: Mapping[str, ArrayLike]) -> None:
        peg_xy, hole_xy = self.sample_positions(rng, 2, self.region_low, self.region_high, 0.12)
        hole_pose = self._pose(
            overrides, "fixture", (*hole_xy, 0.0, *yaw_quat(float(rng.uniform(-math.pi, math.pi))))
        )
        peg_pose = self._pose(overrides, "peg", (*peg_xy, PEG_LENGTH / 2, 0, 0, 0, 1))
        boxes: list[tuple[tuple[float, float, float], tuple[float, float, float]]] = [
            ((HOLE_RADIUS + WALL, HOLE_RADIUS + WALL, HOLE_FLOOR / 2), (0.0, 0.0, HOLE_FLOOR / 2))
        ]
        self.bodies["fixture"] = self._fixture(hole_pose, boxes)
        self.bodies["peg"] = self.world.add_cylinder(
            PEG_RADIUS, PEG_LENGTH, peg_pose, mass=PEG_MASS, rgba=(0.85, 0.2, 0.15, 1.0), friction=1.0
        )

    def _fixture(
        self, pose: np.ndarray, base: list[tuple[tuple[float, float, float], tuple[float, float, float]]]
    ) -> int:
        """The hole fixture: a floor plate and a ring of wall segments, one static rigid body."""
        p, c = self.world.p, self.world.client
        half_len = (HOLE_RADIUS + WALL) * math.tan(math.pi / SEGMENTS) + 0.001
        wall_h = (FIXTURE_HEIGHT - HOLE_FLOOR) / 2
        shapes = [p.GEOM_BOX]
        half_extents = [list(base[0][0])]
        positions = [list(base[0][1])]
        orientations = [[0.0, 0.0, 0.0, 1.0]]
        r = HOLE_RADIUS + WALL / 2
        for i in range(SEGMENTS):
            a = 2 * math.pi * i / SEGMENTS
            shapes.append(p.GEOM_BOX)
            half_extents.append([WALL / 2, half_len, wall_h])
            positions.append([r * math.cos(a), r * math.sin(a), HOLE_FLOOR + wall_h])
            orientations.append(list(yaw_quat(a)))
        col = p.createCollisionShapeArray(
            shapeTypes=shapes,
            halfExtents=half_extents,
            collisionFramePositions=positions,
            collisionFrameOrientations=orientations,
            physicsClientId=c,
        )
        vis = p.createVisualShapeArray(
            shapeTypes=shapes,
            halfExtents=half_extents,
            visualFramePositions=positions,
            visualFrameOrientations=orientations,
            rgbaColors=[[0.25, 0.45, 0.75, 1.0]] * len(shapes),
            physicsClientId=c,
        )
        body = int(
            p.createMultiBody(
                baseMass=0.0,
                baseCollisionShapeIndex=col,
                baseVisualShapeIndex=vis,
                basePosition=pose[:3].tolist(),
                baseOrientation=(pose[3:] / np.linalg.norm(pose[3:])).tolist(),
                physicsClientId=c,
            )
        )
        p.changeDynamics(body, -1, lateralFriction=0.5, physicsClientId=c)
        return body

    @property
    def instructions(self) -> tuple[str, ...]:
        """Instructions (one variation)."""
        return (
            "insert the peg into the hole",
            "put the cylinder into the hole",
            "insert the cylinder in the fixture",
        )

    def expert(self) -> Iterator[Keypose]:
        """Pre-grasp, grasp (off-centre by :meth:`grasp_offset`), raise, pre-release, release; the release
        corrects the measured grasp offset."""
        self._require_reset()
        w = self.world
        peg = w.body_pose(self.bodies["peg"])
        hole = w.body_pose(self.bodies["fixture"])
        top = peg[2] + PEG_LENGTH / 2
        yaw = 0.0  # any yaw grips a cylinder
        grasp_z = top - GRASP_BELOW_TOP
        gx, gy = peg[:2] + self.grasp_offset()
        yield Keypose(self.stage_label(0), top_down((gx, gy, SAFE_Z - 0.04), yaw), True, speed=0.3)
        yield Keypose(
            self.stage_label(1),
            top_down((gx, gy, grasp_z), yaw),
            False,
            speed=0.12,
            gripper_force=60.0,
        )
        yield Keypose(self.stage_label(2), top_down((gx, gy, SAFE_Z), yaw), False, speed=0.2)
        # measured peg pose in the TCP frame after the lift: place the peg's axis, not the TCP, over the hole
        T_tcp = self.plant.fk(self.plant.joint_positions())
        T_peg = pose_to_matrix(w.body_pose(self.bodies["peg"]))
        offset = (np.linalg.inv(T_tcp) @ T_peg)[:3, 3]
        bottom_below_tcp = offset[2] + PEG_LENGTH / 2  # the TCP z axis points down
        xy_off = (T_tcp[:3, :3] @ offset)[:2]
        target_xy = hole[:2] - xy_off
        pre_z = FIXTURE_HEIGHT + bottom_below_tcp + 0.03
        yield Keypose(self.stage_label(3), top_down((*target_xy, pre_z), yaw), False, speed=0.25, settle=0.15)
        release_z = HOLE_FLOOR + 0.006 + bottom_below_tcp
        yield Keypose(
            self.stage_label(4), top_down((*target_xy, release_z), yaw), True, speed=0.05, settle=0.3
        )

    def ground_truth(self) -> dict[str, float]:
        """The peg relative to the hole and to the gripper (``sim.diagnosis.insertion_truth``)."""
        self._require_reset()
        w = self.world
        gripper = self.plant.gripper
        return insertion_truth(
            obj_pose=w.body_pose(self.bodies["peg"]),
            obj_start=self.start_poses["peg"],
            target_pose=w.body_pose(self.bodies["fixture"]),
            T_tcp=self.plant.fk(self.plant.joint_positions()),
            gripper_closed=gripper.target_width < gripper.spec.max_width * 0.5,
            half_height=PEG_LENGTH / 2,
            entry_z=FIXTURE_HEIGHT,
            seat_z=HOLE_FLOOR,
            clearance=HOLE_RADIUS - PEG_RADIUS,
        )

    def diagnose(self, trace: Sequence[dict[str, float]], success: bool) -> Diagnosis:
        """The episode's failure class (:func:`metadp_deploy.sim.diagnosis.diagnose_insertion`)."""
        return diagnose_insertion(trace, success, noun="peg")

    def success(self) -> bool:
        """Peg in the hole: axis within 4 mm, bottom within 15 mm of the floor, upright, gripper open."""
        self._require_reset()
        peg = self.world.body_pose(self.bodies["peg"])
        hole = self.world.body_pose(self.bodies["fixture"])
        axis_off = float(np.linalg.norm(peg[:2] - hole[:2]))
        bottom = peg[2] - PEG_LENGTH / 2
        opened = self.plant.gripper.target_width > self.plant.gripper.spec.max_width * 0.5
        return axis_off < 0.004 and bottom < HOLE_FLOOR + 0.015 and tilt(peg) < math.radians(10) and opened
