"""``stack-blocks`` (Panda): stack N blocks of one colour on the target pad (compositional, repeated cycles).

Four 40 mm blocks of the target colour and two of a distractor colour lie on the table with a thin grey
target pad. Variation ``v`` asks for ``COUNTS[v % 3]`` blocks of colour ``COLORS[v // 3]`` (5 colours × 3
counts = 15 variations). The expert repeats pre-grasp → grasp → raise → pre-release → release for each block,
stacking them on the pad (each block turned to the stack's orientation modulo 90°). Success: ``N`` blocks of
the target colour stand on the pad, one above the other (each within 15 mm of the pad centre in xy), and the
gripper is open.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping

import numpy as np
from numpy.typing import ArrayLike

from metadp_deploy.sim.expert import Keypose, top_down
from metadp_deploy.sim.tasks.base import Task, body_yaw, wrap_symmetric, yaw_quat

__all__ = ["COLORS", "COUNTS", "StackBlocks"]

COLORS: tuple[tuple[str, tuple[float, float, float, float]], ...] = (
    ("red", (0.85, 0.15, 0.12, 1.0)),
    ("green", (0.15, 0.7, 0.2, 1.0)),
    ("blue", (0.15, 0.3, 0.85, 1.0)),
    ("yellow", (0.9, 0.8, 0.1, 1.0)),
    ("purple", (0.55, 0.2, 0.7, 1.0)),
)
COUNTS = (2, 3, 4)
HALF = 0.02
BLOCK_MASS = 0.05
PAD_HALF = (0.05, 0.05, 0.002)
N_TARGET = 4
N_DISTRACTOR = 2
SAFE_Z = 0.26


class StackBlocks(Task):
    """Stack N blocks of the named colour on the pad (15 variations)."""

    name = "stack-blocks"
    robot = "panda"
    num_variations = len(COLORS) * len(COUNTS)
    workspace_center = (0.5, 0.0, 0.04)
    max_keyposes = 25

    @property
    def color(self) -> str:
        """The target colour name."""
        return COLORS[self.variation // len(COUNTS)][0]

    @property
    def count(self) -> int:
        """How many blocks to stack."""
        return COUNTS[self.variation % len(COUNTS)]

    def _build(self, rng: np.random.Generator, overrides: Mapping[str, ArrayLike]) -> None:
        w = self.world
        ci = self.variation // len(COUNTS)
        distract = int(rng.choice([i for i in range(len(COLORS)) if i != ci]))
        xy = self.sample_positions(rng, 1 + N_TARGET + N_DISTRACTOR, (0.36, -0.24), (0.64, 0.24), 0.095)
        pad_pose = self._pose(
            overrides, "pad", (*xy[0], PAD_HALF[2], *yaw_quat(float(rng.uniform(-0.6, 0.6))))
        )
        self.bodies["pad"] = w.add_box(PAD_HALF, pad_pose, rgba=(0.75, 0.75, 0.78, 1.0), friction=0.8)
        for i in range(N_TARGET + N_DISTRACTOR):
            target = i < N_TARGET
            name = f"target{i}" if target else f"distractor{i - N_TARGET}"
            pose = self._pose(
                overrides, name, (*xy[1 + i], HALF, *yaw_quat(float(rng.uniform(-math.pi, math.pi))))
            )
            color = COLORS[ci if target else distract][1]
            self.bodies[name] = w.add_box((HALF, HALF, HALF), pose, mass=BLOCK_MASS, rgba=color, friction=1.0)

    @property
    def instructions(self) -> tuple[str, ...]:
        """Instructions naming the count and colour."""
        n, c = self.count, self.color
        return (
            f"stack {n} {c} blocks",
            f"place {n} of the {c} cubes on top of each other",
            f"build a tall tower out of {n} {c} cubes",
        )

    def _stacked(self) -> list[str]:
        """Target blocks resting on the pad column, bottom to top."""
        pad = self.world.body_pose(self.bodies["pad"])
        on = []
        for name, body in self.bodies.items():
            if name.startswith("target"):
                pose = self.world.body_pose(body)
                if np.linalg.norm(pose[:2] - pad[:2]) < 0.015:
                    on.append((pose[2], name))
        on.sort()
        out: list[str] = []
        for k, (z, name) in enumerate(on):
            expect = 2 * PAD_HALF[2] + HALF + 2 * HALF * k
            if abs(z - expect) > 0.006:
                break
            out.append(name)
        return out

    def expert(self) -> Iterator[Keypose]:
        """One pick-and-place pass per block (nearest unstacked target block first)."""
        self._require_reset()
        w = self.world
        pad = w.body_pose(self.bodies["pad"])
        stack_yaw = body_yaw(pad)
        stage = 0
        via: tuple[np.ndarray, ...] = ()
        for level in range(self.count):
            stacked = set(self._stacked())
            free = [n for n in self.bodies if n.startswith("target") and n not in stacked]
            if not free:
                return
            tcp = self.plant.fk(self.plant.joint_positions())[:3, 3]
            name = min(free, key=lambda n: float(np.linalg.norm(w.body_pose(self.bodies[n])[:2] - tcp[:2])))
            blk = w.body_pose(self.bodies[name])
            yaw = wrap_symmetric(body_yaw(blk), math.pi / 2)
            grasp_z = blk[2]
            yield Keypose(
                self.stage_label(stage),
                top_down((blk[0], blk[1], grasp_z + 0.1), yaw),
                True,
                via=via,
                speed=0.4,
            )
            yield Keypose(
                self.stage_label(stage + 1),
                top_down((blk[0], blk[1], grasp_z), yaw),
                False,
                speed=0.15,
                gripper_force=30.0,
            )
            yield Keypose(
                self.stage_label(stage + 2), top_down((blk[0], blk[1], SAFE_Z), yaw), False, speed=0.35
            )
            held = w.body_pose(self.bodies[name])
            T_tcp = self.plant.fk(self.plant.joint_positions())
            off_world = held[:3] - T_tcp[:3, 3]
            # turn the block onto the stack's orientation; its offset from the TCP turns with it
            d_yaw = wrap_symmetric(stack_yaw - body_yaw(held), math.pi / 2)
            c, s = math.cos(d_yaw), math.sin(d_yaw)
            off_xy = np.array([c * off_world[0] - s * off_world[1], s * off_world[0] + c * off_world[1]])
            tcp_yaw = yaw + d_yaw
            bottom_below_tcp = -off_world[2] + HALF
            place_bottom = 2 * PAD_HALF[2] + 2 * HALF * level
            xy = pad[:2] - off_xy
            yield Keypose(
                self.stage_label(stage + 3),
                top_down((*xy, place_bottom + bottom_below_tcp + 0.04), tcp_yaw),
                False,
                speed=0.35,
                settle=0.12,
            )
            yield Keypose(
                self.stage_label(stage + 4),
                top_down((*xy, place_bottom + bottom_below_tcp + 0.003), tcp_yaw),
                True,
                speed=0.08,
                settle=0.2,
            )
            stage += 5
            # the next pre-grasp first rises straight up, clear of the tower (a via point, not a keyframe)
            via = (top_down((*xy, SAFE_Z), tcp_yaw),)

    def success(self) -> bool:
        """``count`` target blocks stacked on the pad and the gripper open."""
        self._require_reset()
        opened = self.plant.gripper.target_width > self.plant.gripper.spec.max_width * 0.5
        return len(self._stacked()) >= self.count and opened
