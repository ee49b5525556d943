"""``open-drawer`` (Panda): open the bottom, middle or top drawer of a cabinet (articulated, prismatic).

The cabinet (a static housing with three drawers on prismatic joints with friction) stands in front of the
robot, facing it, at a random place and yaw. Each drawer has a horizontal bar handle. Variation ``v`` opens
drawer ``DRAWERS[v]``. The expert follows the paper's cyclic schedule: pre-grasp (in front of the handle),
grasp (close on the bar, the hand tilted down by 30°), pull (straight back by 0.2 m). Success: the drawer
is open by more than 0.15 m.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping

import numpy as np
from numpy.typing import ArrayLike, NDArray

from metadp_deploy.sim.expert import Keypose
from metadp_deploy.sim.tasks.base import Task, yaw_quat
from metadp_deploy.sim.world import pose_to_matrix

__all__ = ["DRAWERS", "OpenDrawer"]

DRAWERS = ("bottom", "middle", "top")
WIDTH = 0.36  # along cabinet y
DEPTH = 0.30  # along cabinet x (x points out of the front)
PLINTH = 0.10
DRAWER_H = 0.11
WALL = 0.012
HEIGHT = PLINTH + 3 * DRAWER_H + 2 * WALL
BAR_RADIUS = 0.008  # vertical round handle bar
BAR_LENGTH = 0.09
BAR_GAP = 0.03  # between the drawer front and the bar's surface
PITCH = math.radians(
    30
)  # the hand approaches tilted down by this much (keeps the Panda well inside its limits)
TRAVEL = 0.24
PULL = 0.2
FRICTION_FORCE = 3.0  # N of sliding friction in each drawer's joint


def _drawer_z(i: int) -> float:
    return PLINTH + WALL / 2 + DRAWER_H / 2 + i * DRAWER_H


class OpenDrawer(Task):
    """Open one of three drawers (3 variations; cyclic pre-grasp → grasp → pull)."""

    name = "open-drawer"
    robot = "panda"
    num_variations = len(DRAWERS)
    workspace_center = (0.55, 0.0, 0.22)

    def _build(self, rng: np.random.Generator, overrides: Mapping[str, ArrayLike]) -> None:
        x = float(rng.uniform(0.80, 0.88))
        y = float(rng.uniform(-0.12, 0.12))
        yaw = math.pi + float(rng.uniform(-0.35, 0.35))
        pose = self._pose(overrides, "cabinet", (x, y, 0.0, *yaw_quat(yaw)))
        self.bodies["cabinet"] = self._cabinet(pose)

    def _cabinet(self, pose: NDArray[np.float64]) -> int:
        p, c = self.world.p, self.world.client
        hx, hy = DEPTH / 2, WIDTH / 2
        housing = [
            ((hx, hy, PLINTH / 2), (0.0, 0.0, PLINTH / 2)),  # plinth
            ((hx, hy, WALL / 2), (0.0, 0.0, HEIGHT - WALL / 2)),  # top
            ((hx, WALL / 2, HEIGHT / 2), (0.0, hy - WALL / 2, HEIGHT / 2)),  # sides
            ((hx, WALL / 2, HEIGHT / 2), (0.0, -hy + WALL / 2, HEIGHT / 2)),
            ((WALL / 2, hy, HEIGHT / 2), (-hx + WALL / 2, 0.0, HEIGHT / 2)),  # back
        ]
        col = p.createCollisionShapeArray(
            shapeTypes=[p.GEOM_BOX] * len(housing),
            halfExtents=[list(h) for h, _ in housing],
            collisionFramePositions=[list(q) for _, q in housing],
            physicsClientId=c,
        )
        vis = p.createVisualShapeArray(
            shapeTypes=[p.GEOM_BOX] * len(housing),
            halfExtents=[list(h) for h, _ in housing],
            visualFramePositions=[list(q) for _, q in housing],
            rgbaColors=[[0.55, 0.4, 0.28, 1.0]] * len(housing),
            physicsClientId=c,
        )
        inner_hy = hy - WALL - 0.002
        d_hz = DRAWER_H / 2 - 0.006
        d_hx = hx - WALL
        bar_x = d_hx + BAR_GAP + BAR_RADIUS
        stand_z = BAR_LENGTH / 2 - 0.005
        types = [p.GEOM_BOX, p.GEOM_CYLINDER, p.GEOM_BOX, p.GEOM_BOX]
        half = [
            [d_hx, inner_hy, d_hz],
            [0, 0, 0],
            [BAR_GAP / 2 + 0.004, 0.006, 0.005],
            [BAR_GAP / 2 + 0.004, 0.006, 0.005],
        ]
        pos = [
            [0.0, 0.0, 0.0],
            [bar_x, 0.0, 0.0],
            [d_hx + BAR_GAP / 2, 0.0, stand_z],
            [d_hx + BAR_GAP / 2, 0.0, -stand_z],
        ]
        colors = [
            [0.8, 0.7, 0.55, 1.0],
            [0.25, 0.25, 0.28, 1.0],
            [0.25, 0.25, 0.28, 1.0],
            [0.25, 0.25, 0.28, 1.0],
        ]
        link_cols, link_vis = [], []
        for _ in range(3):
            link_cols.append(
                p.createCollisionShapeArray(
                    shapeTypes=types,
                    halfExtents=half,
                    radii=[0, BAR_RADIUS, 0, 0],
                    lengths=[0, BAR_LENGTH, 0, 0],
                    collisionFramePositions=pos,
                    physicsClientId=c,
                )
            )
            link_vis.append(
                p.createVisualShapeArray(
                    shapeTypes=types,
                    halfExtents=half,
                    radii=[0, BAR_RADIUS, 0, 0],
                    lengths=[0, BAR_LENGTH, 0, 0],
                    visualFramePositions=pos,
                    rgbaColors=colors,
                    physicsClientId=c,
                )
            )
        body = int(
            p.createMultiBody(
                baseMass=0.0,
                baseCollisionShapeIndex=col,
                baseVisualShapeIndex=vis,
                basePosition=pose[:3].tolist(),
                baseOrientation=(pose[3:] / np.linalg.norm(pose[3:])).tolist(),
                linkMasses=[0.5] * 3,
                linkCollisionShapeIndices=link_cols,
                linkVisualShapeIndices=link_vis,
                linkPositions=[[WALL / 2, 0.0, _drawer_z(i)] for i in range(3)],
                linkOrientations=[[0, 0, 0, 1]] * 3,
                linkInertialFramePositions=[[0, 0, 0]] * 3,
                linkInertialFrameOrientations=[[0, 0, 0, 1]] * 3,
                linkParentIndices=[0] * 3,
                linkJointTypes=[p.JOINT_PRISMATIC] * 3,
                linkJointAxis=[[1, 0, 0]] * 3,
                physicsClientId=c,
            )
        )
        for j in range(3):
            p.changeDynamics(
                body, j, jointLowerLimit=0.0, jointUpperLimit=TRAVEL, lateralFriction=1.0, physicsClientId=c
            )
            p.setJointMotorControl2(
                body, j, p.VELOCITY_CONTROL, targetVelocity=0.0, force=FRICTION_FORCE, physicsClientId=c
            )
        return body

    @property
    def instructions(self) -> tuple[str, ...]:
        """Instructions naming the drawer."""
        d = DRAWERS[self.variation]
        return (
            f"open the {d} drawer",
            f"grip the {d} handle and pull the {d} drawer open",
            f"slide the {d} drawer open",
        )

    def opening(self, drawer: int | None = None) -> float:
        """How far a drawer (default: the target) is open, metres."""
        j = self.variation if drawer is None else drawer
        return float(
            self.world.p.getJointState(self.bodies["cabinet"], j, physicsClientId=self.world.client)[0]
        )

    def _handle_frame(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """World position of the target handle's centre and the cabinet's outward front normal."""
        body = self.bodies["cabinet"]
        T_link = pose_to_matrix(self.world.body_pose(body, self.variation))
        local = np.array([DEPTH / 2 - WALL + BAR_GAP + BAR_RADIUS, 0.0, 0.0, 1.0])
        return (T_link @ local)[:3], T_link[:3, 0].copy()

    @staticmethod
    def _facing(position: NDArray[np.float64], normal: NDArray[np.float64]) -> NDArray[np.float64]:
        """TCP pose at ``position``: tool z into the cabinet, tilted down by PITCH; horizontal fingers."""
        inward = np.array([-normal[0], -normal[1], 0.0])
        inward /= np.linalg.norm(inward)
        z = inward * math.cos(PITCH) + np.array([0.0, 0.0, -math.sin(PITCH)])
        y = np.cross(np.array([0.0, 0.0, 1.0]), inward)
        x = np.cross(y, z)
        T = np.eye(4)
        T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, position
        return T

    def expert(self) -> Iterator[Keypose]:
        """Pre-grasp in front of the handle, grasp it, pull straight back."""
        self._require_reset()
        handle, n = self._handle_frame()
        yield Keypose(self.stage_label(0), self._facing(handle + n * 0.12, n), True, joint_space=True)
        yield Keypose(self.stage_label(1), self._facing(handle, n), False, speed=0.12, gripper_force=60.0)
        yield Keypose(self.stage_label(2), self._facing(handle + n * PULL, n), False, speed=0.12, settle=0.15)

    def success(self) -> bool:
        """The target drawer is open by more than 0.15 m."""
        self._require_reset()
        return self.opening() > 0.15
