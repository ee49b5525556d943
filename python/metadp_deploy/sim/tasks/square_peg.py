"""``square-peg`` (Panda): put the square ring onto the peg of the named colour (high precision).

A square ring (60 mm outside, 32 mm square hole, 20 mm high) lies on the table; a base bar carries three
square pegs (24 mm, so 4 mm clearance per side) of different colours. Variation ``v`` names the target
colour ``COLORS[v]``; the two other pegs get other colours. The expert: pre-grasp above the ring, grasp
across it, raise, pre-release above the target peg with the ring turned to the peg's orientation (modulo
90°), release (lower it over the peg and open). Success: the ring is around the target peg (centre within
6 mm of the peg axis, ring bottom below the peg top) and the gripper is open.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence

import numpy as np
from numpy.typing import ArrayLike

from metadp_deploy.sim.diagnosis import Diagnosis, diagnose_insertion, insertion_truth
from metadp_deploy.sim.expert import Keypose, top_down
from metadp_deploy.sim.tasks.base import Task, body_yaw, wrap_symmetric, yaw_quat
from metadp_deploy.sim.world import pose_to_matrix

__all__ = ["COLORS", "SquarePeg"]

COLORS: tuple[tuple[str, tuple[float, float, float, float]], ...] = (
    ("red", (0.85, 0.15, 0.12, 1.0)),
    ("green", (0.15, 0.7, 0.2, 1.0)),
    ("blue", (0.15, 0.3, 0.85, 1.0)),
    ("yellow", (0.9, 0.8, 0.1, 1.0)),
    ("purple", (0.55, 0.2, 0.7, 1.0)),
    ("orange", (0.95, 0.5, 0.1, 1.0)),
)
RING_OUT = 0.030  # half outer size
RING_IN = 0.016  # half hole size
RING_H = 0.02
RING_MASS = 0.06
PEG_HALF = 0.012
PEG_H = 0.07
BASE_H = 0.012
PEG_SPACING = 0.11
SAFE_Z = 0.2


class SquarePeg(Task):
    """Put the square ring onto the peg of one colour (6 variations)."""

    name = "square-peg"
    robot = "panda"
    grasp_labels = ("pre-grasp", "grasp")
    num_variations = len(COLORS)
    workspace_center = (0.5, 0.0, 0.04)

    def _build(self, rng: np.random.Generator, overrides: Mapping[str, ArrayLike]) -> None:
        w = self.world
        # base bar across y in front of the robot, ring on the left or right of it
        base_xy = np.array([rng.uniform(0.50, 0.60), rng.uniform(-0.08, 0.08)])
        base_yaw = float(rng.uniform(-0.35, 0.35))
        ring_side = 1.0 if rng.random() < 0.5 else -1.0
        ring_xy = np.array([rng.uniform(0.33, 0.42), ring_side * rng.uniform(0.12, 0.22)])
        ring_yaw = float(rng.uniform(-math.pi / 4, math.pi / 4))
        base_pose = self._pose(overrides, "base", (*base_xy, BASE_H / 2, *yaw_quat(base_yaw)))
        ring_pose = self._pose(overrides, "ring", (*ring_xy, RING_H / 2, *yaw_quat(ring_yaw)))
        others = [i for i in range(len(COLORS)) if i != self.variation]
        picks = [self.variation, *rng.choice(others, size=2, replace=False).tolist()]
        order = rng.permutation(3)
        self.target_slot = int(np.nonzero(order == 0)[0][0])
        self.bodies["base"] = w.add_box(
            (0.02, 1.5 * PEG_SPACING, BASE_H / 2), base_pose, rgba=(0.55, 0.45, 0.35, 1.0), friction=0.6
        )
        T_base = pose_to_matrix(base_pose)
        for slot in range(3):
            color = COLORS[picks[int(order[slot])]][1]
            local = np.array([0.0, (slot - 1) * PEG_SPACING, BASE_H / 2 + PEG_H / 2, 1.0])
            pos = (T_base @ local)[:3]
            pose = self._pose(overrides, f"peg{slot}", (*pos, *base_pose[3:]))
            self.bodies[f"peg{slot}"] = w.add_box(
                (PEG_HALF, PEG_HALF, PEG_H / 2), pose, rgba=color, friction=0.4
            )
        wall = RING_OUT - RING_IN
        self.bodies["ring"] = w.add_compound(
            [
                ((RING_OUT, wall / 2, RING_H / 2), (0.0, RING_IN + wall / 2, 0.0)),
                ((RING_OUT, wall / 2, RING_H / 2), (0.0, -RING_IN - wall / 2, 0.0)),
                ((wall / 2, RING_IN, RING_H / 2), (RING_IN + wall / 2, 0.0, 0.0)),
                ((wall / 2, RING_IN, RING_H / 2), (-RING_IN - wall / 2, 0.0, 0.0)),
            ],
            ring_pose,
            mass=RING_MASS,
            rgba=(0.9, 0.9, 0.85, 1.0),
            friction=1.0,
        )

    def _may_touch(self, a: str, b: str) -> bool:
        return {a, b} <= {"base", "peg0", "peg1", "peg2"}

    @property
    def instructions(self) -> tuple[str, ...]:
        """Instructions naming the target colour."""
        c = COLORS[self.variation][0]
        return (
            f"put the square ring onto the {c} peg",
            f"place the ring on the {c} spoke",
            f"slide the square onto the {c} post",
        )

    def expert(self) -> Iterator[Keypose]:
        """Grasp across the ring (off-centre by :meth:`grasp_offset`), carry it over the target peg aligned to
        it, lower it on and open."""
        self._require_reset()
        w = self.world
        ring = w.body_pose(self.bodies["ring"])
        ring_yaw = body_yaw(ring)
        grasp_z = ring[2] + 0.002
        gx, gy = ring[:2] + self.grasp_offset()
        yield Keypose(self.stage_label(0), top_down((gx, gy, grasp_z + 0.1), ring_yaw), True, speed=0.35)
        yield Keypose(
            self.stage_label(1),
            top_down((gx, gy, grasp_z), ring_yaw),
            False,
            speed=0.15,
            gripper_force=40.0,
        )
        yield Keypose(self.stage_label(2), top_down((gx, gy, SAFE_Z), ring_yaw), False, speed=0.3)
        peg = w.body_pose(self.bodies[f"peg{self.target_slot}"])
        T_tcp = self.plant.fk(self.plant.joint_positions())
        T_ring = pose_to_matrix(w.body_pose(self.bodies["ring"]))
        T_tcp_ring = np.linalg.inv(T_tcp) @ T_ring
        # turn the TCP so the ring's yaw matches the peg's (ring and peg are 90° symmetric)
        d_yaw = wrap_symmetric(body_yaw(peg) - body_yaw(matrix_pose(T_ring)), math.pi / 2)
        tcp_yaw = body_yaw(matrix_pose(T_tcp)) + d_yaw
        T_goal = top_down((0.0, 0.0, 0.0), tcp_yaw)
        ring_in_goal = (T_goal @ T_tcp_ring)[:3, 3]  # ring offset at the goal orientation (world axes)
        peg_top = peg[2] + PEG_H / 2
        xy = peg[:2] - ring_in_goal[:2]
        bottom_below_tcp = -ring_in_goal[2] + RING_H / 2
        pre_z = peg_top + bottom_below_tcp + 0.03
        yield Keypose(self.stage_label(3), top_down((*xy, pre_z), tcp_yaw), False, speed=0.3, settle=0.15)
        rel_z = peg_top - 0.035 + bottom_below_tcp
        yield Keypose(self.stage_label(4), top_down((*xy, rel_z), tcp_yaw), True, speed=0.06, settle=0.3)

    def ground_truth(self) -> dict[str, float]:
        """The ring relative to the target peg and to the gripper (``sim.diagnosis.insertion_truth``)."""
        self._require_reset()
        w = self.world
        gripper = self.plant.gripper
        target = w.body_pose(self.bodies[f"peg{self.target_slot}"])
        return insertion_truth(
            obj_pose=w.body_pose(self.bodies["ring"]),
            obj_start=self.start_poses["ring"],
            target_pose=target,
            T_tcp=self.plant.fk(self.plant.joint_positions()),
            gripper_closed=gripper.target_width < gripper.spec.max_width * 0.5,
            half_height=RING_H / 2,
            entry_z=float(target[2]) + PEG_H / 2,
            seat_z=BASE_H,
            clearance=RING_IN - PEG_HALF,
        )

    def diagnose(self, trace: Sequence[dict[str, float]], success: bool) -> Diagnosis:
        """The episode's failure class (:func:`metadp_deploy.sim.diagnosis.diagnose_insertion`)."""
        return diagnose_insertion(trace, success, noun="ring")

    def success(self) -> bool:
        """Ring around the target peg, gripper open."""
        self._require_reset()
        ring = self.world.body_pose(self.bodies["ring"])
        peg = self.world.body_pose(self.bodies[f"peg{self.target_slot}"])
        off = float(np.linalg.norm(ring[:2] - peg[:2]))
        below = ring[2] - RING_H / 2 < peg[2] + PEG_H / 2 - 0.01
        opened = self.plant.gripper.target_width > self.plant.gripper.spec.max_width * 0.5
        return off < 0.006 and below and opened


def matrix_pose(T: np.ndarray) -> np.ndarray:
    """4×4 → (7,) pose (local helper)."""
    from metadp_deploy.sim.world import matrix_to_pose

    return matrix_to_pose(T)
