"""The twin environment: world + robot + cameras + task, and expert rollouts that record episodes.

::

    with TwinEnv("square-peg") as env:            # sim-panda, RLBench-like rig
        env.reset(seed=0, variation=2)
        frames = env.render()                      # {camera name: RenderedFrame}
        result = env.run_expert()                  # dense trajectory, keyframes, images at keyframes
        result.success
        episode = result.to_episode("square-peg-000000")   # metadp_deploy.data.Episode
"""

from __future__ import annotations

import dataclasses
import logging
from types import TracebackType
from typing import Any

import numpy as np
from numpy.typing import NDArray

from metadp_deploy.robots.base import RobotState
from metadp_deploy.sim.cameras import RIG_NAMES, RenderedFrame, SimCamera, make_rig
from metadp_deploy.sim.expert import ExpertError, execute_keypose, hold
from metadp_deploy.sim.robots import SIM_ROBOT_NAMES, SimRobot, make_sim_robot
from metadp_deploy.sim.tasks.registry import TASK_ROBOTS, make_task
from metadp_deploy.sim.world import SimConfig, SimWorld

logger = logging.getLogger(__name__)

__all__ = ["ExpertResult", "TwinEnv"]

DEFAULT_RIG = {"sim-ur3": "paper", "sim-panda": "rlbench"}


@dataclasses.dataclass
class ExpertResult:
    """One expert rollout, recorded at the control rate.

    Attributes:
        task, variation, seed, robot: what was run (``robot`` is ``"ur3"``/``"panda"``).
        instructions: the variation's instructions.
        success: the oracle's verdict at the end.
        error: why the expert stopped early (None when it finished).
        timestamps: ``(T,)`` simulated seconds.
        q, qd: ``(T, D)`` joint positions (rad) and velocities (rad/s).
        ee_pose: ``(T, 7)`` TCP poses.
        gripper_open: ``(T,)`` commanded openness (1 open, 0 closed).
        gripper_width: ``(T,)`` measured opening, m.
        keyframes: frame index of each keypose (the first is frame 0, the initial state).
        labels: label of each stage (``len(keyframes) - 1``).
        image_frames: frames with camera images.
        images: per camera, the frames rendered at ``image_frames``.
        scene: the task's scene description at reset.
        collisions: unintended contacts seen during the rollout (an arm link touching anything, or a finger
            touching the table), as ``"frame: robot link <i> - body <j> link <k>"``; empty for a clean run.
    """

    task: str
    variation: int
    seed: int
    robot: str
    instructions: tuple[str, ...]
    success: bool = False
    error: str | None = None
    timestamps: list[float] = dataclasses.field(default_factory=list)
    q: list[NDArray[np.float64]] = dataclasses.field(default_factory=list)
    qd: list[NDArray[np.float64]] = dataclasses.field(default_factory=list)
    ee_pose: list[NDArray[np.float64]] = dataclasses.field(default_factory=list)
    gripper_open: list[float] = dataclasses.field(default_factory=list)
    gripper_width: list[float] = dataclasses.field(default_factory=list)
    keyframes: list[int] = dataclasses.field(default_factory=list)
    labels: list[str] = dataclasses.field(default_factory=list)
    image_frames: list[int] = dataclasses.field(default_factory=list)
    images: dict[str, list[RenderedFrame]] = dataclasses.field(default_factory=dict)
    scene: dict[str, Any] = dataclasses.field(default_factory=dict)
    collisions: list[str] = dataclasses.field(default_factory=list)

    @property
    def num_frames(self) -> int:
        """T."""
        return len(self.timestamps)

    def to_episode(self, name: str, *, depth: str = "uint16") -> Any:
        """This rollout as a :class:`metadp_deploy.data.Episode` (depth ``"uint16"`` mm or ``"float32"`` m).

        Images come from the frames rendered during the rollout; a static camera stores one pose.
        """
        from metadp_deploy.data import CameraStream, Episode

        if depth not in ("uint16", "float32"):
            raise ValueError(f"depth: expected 'uint16' or 'float32', got {depth!r}")
        cams = []
        for cam, frames in self.images.items():
            poses = np.stack([f.T_world_cam for f in frames])
            static = bool(np.allclose(poses, poses[0], atol=1e-9))
            depth_arr: NDArray[np.uint16] | NDArray[np.float32] = (
                np.stack([f.depth_mm for f in frames])
                if depth == "uint16"
                else np.stack([f.depth for f in frames])
            )
            cams.append(
                CameraStream(
                    name=cam,
                    K=frames[0].K,
                    T_world_cam=poses[0] if static else poses,
                    rgb=np.stack([f.rgb for f in frames]),
                    depth=depth_arr,
                    depth_scale=0.001 if depth == "uint16" else 1.0,
                )
            )
        return Episode(
            name=name,
            task=self.task,
            variation=self.variation,
            instructions=self.instructions,
            robot=self.robot,
            timestamps=np.asarray(self.timestamps),
            ee_pose=np.stack(self.ee_pose),
            gripper_open=np.asarray(self.gripper_open, dtype=np.float32),
            gripper_width=np.asarray(self.gripper_width, dtype=np.float32),
            joint_positions=np.stack(self.q),
            joint_velocities=np.stack(self.qd),
            keyframes=np.asarray(self.keyframes, dtype=np.int64),
            image_frames=np.asarray(self.image_frames, dtype=np.int64),
            cameras=tuple(cams),
            labels=tuple(self.labels),
            metadata={"source": "metadp_deploy.sim", "seed": self.seed, "scene": self.scene},
        )


class TwinEnv:
    """A task scene with its robot and camera rig.

    Args:
        task: task name (see :data:`metadp_deploy.sim.tasks.TASK_NAMES`).
        robot: ``"sim-ur3"`` or ``"sim-panda"`` (default: the task's robot; another one is an error).
        rig: ``"paper"``, ``"rlbench"`` or None for the robot's default (UR3: paper, Panda: rlbench).
        realtime: pace the robot's ``wait_state`` by the wall clock.
        depth_noise, dropout: camera depth noise (m at 1 m) and dropout fraction.
        sim_config: physics settings.
    """

    def __init__(
        self,
        task: str,
        *,
        robot: str | None = None,
        rig: str | None = None,
        realtime: bool = False,
        depth_noise: float = 0.0,
        dropout: float = 0.0,
        sim_config: SimConfig | None = None,
    ) -> None:
        if task not in TASK_ROBOTS:
            raise ValueError(f"task: unknown task {task!r}; expected one of {list(TASK_ROBOTS)}")
        want = TASK_ROBOTS[task]
        robot = robot or want
        if robot not in SIM_ROBOT_NAMES:
            raise ValueError(f"robot: unknown twin robot {robot!r}; expected one of {list(SIM_ROBOT_NAMES)}")
        if robot != want:
            raise ValueError(f"robot: task {task!r} is defined for {want!r}, got {robot!r}")
        rig = rig or DEFAULT_RIG[robot]
        if rig not in RIG_NAMES:
            raise ValueError(f"rig: unknown rig {rig!r}; expected one of {list(RIG_NAMES)}")
        self.world = SimWorld(sim_config)
        try:
            self.table = self.world.add_table()
            self.robot: SimRobot = make_sim_robot(robot, self.world, realtime=realtime)
            self.task = make_task(task, self.world, self.robot.plant)
            plant = self.robot.plant
            hand = (plant.body, plant.flange_link)
            self.cameras: list[SimCamera] = make_rig(
                rig,
                self.world,
                workspace_center=self.task.workspace_center,
                wrist=hand,
                robot=plant.name,
                depth_noise=depth_noise,
                dropout=dropout,
            )
        except BaseException:
            self.world.close()
            raise
        self.rig = rig
        self._rng = np.random.default_rng(0)

    # ---- lifecycle ------------------------------------------------------------------------------------
    def close(self) -> None:
        """Disconnect the robot and close the world."""
        if self.robot.is_connected:
            self.robot.disconnect()
        self.world.close()

    def __enter__(self) -> TwinEnv:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    # ---- episode --------------------------------------------------------------------------------------
    def reset(self, seed: int, variation: int = 0, **kwargs: Any) -> tuple[str, ...]:
        """New scene (see :meth:`Task.reset`); connects the robot. Returns the instructions."""
        if self.robot.is_connected:
            self.robot.stop()
        self.task.reset(seed, variation, **kwargs)
        if not self.robot.is_connected:
            self.robot.connect()
        else:
            self.robot.stop()
        self._rng = np.random.default_rng([seed, variation, 104729])
        return self.task.instructions

    def render(self) -> dict[str, RenderedFrame]:
        """One frame from every camera, by name."""
        return {c.name: c.render(self._rng) for c in self.cameras}

    def success(self) -> bool:
        """The task's oracle."""
        return self.task.success()

    def run_expert(self, *, images: bool = True, image_every: int = 0) -> ExpertResult:
        """Reset must have been called. Run the scripted expert and record the rollout.

        Args:
            images: render the cameras at every keyframe.
            image_every: also render every ``image_every`` control frames (0: keyframes only).
        """
        task, robot = self.task, self.robot
        res = ExpertResult(
            task=task.name,
            variation=task.variation,
            seed=task.seed,
            robot=robot.plant.name,
            instructions=task.instructions,
            scene=task.describe(),
        )
        grip_open = [True]

        def on_frame(state: RobotState) -> None:
            res.timestamps.append(state.controller_time)
            res.q.append(state.q)
            res.qd.append(state.qd)
            res.ee_pose.append(state.tcp_pose)
            grip_open[0] = state.gripper.is_open
            res.gripper_open.append(1.0 if state.gripper.is_open else 0.0)
            res.gripper_width.append(state.gripper.width)
            if images and image_every > 0 and (len(res.timestamps) - 1) % image_every == 0:
                self._snap(res, len(res.timestamps) - 1)
            if len(res.collisions) < 20:
                res.collisions.extend(self._collisions(len(res.timestamps) - 1))

        on_frame(robot.read_state())
        res.keyframes.append(0)
        if images:
            self._snap(res, 0)
        try:
            for n, kp in enumerate(task.expert()):
                if n >= task.max_keyposes:
                    raise ExpertError(f"task {task.name!r}: more than {task.max_keyposes} keyposes")
                execute_keypose(robot, kp, on_frame)
                idx = len(res.timestamps) - 1
                res.keyframes.append(idx)
                res.labels.append(kp.label)
                if images and (not res.image_frames or res.image_frames[-1] != idx):
                    self._snap(res, idx)
            hold(robot, 0.3, on_frame)  # let the scene come to rest before the verdict
        except ExpertError as exc:
            res.error = str(exc)
            logger.info("expert stopped: %s", exc)
        res.success = res.error is None and task.success()
        return res

    def _collisions(self, frame: int) -> list[str]:
        """Unintended robot contacts now: arm links with anything, fingers with the table."""
        plant = self.robot.plant
        fingers = set(plant.gripper.joints)  # a finger's link index equals its joint index
        out = []
        for c in self.world.p.getContactPoints(bodyA=plant.body, physicsClientId=self.world.client):
            link, other, other_link = int(c[3]), int(c[2]), int(c[4])
            if other == plant.body:
                continue
            if link in fingers and other != self.table:
                continue  # grasping, or touching a handle/object with the fingers, is intended
            out.append(f"{frame}: robot link {link} - body {other} link {other_link}")
        return out

    def _snap(self, res: ExpertResult, frame: int) -> None:
        res.image_frames.append(frame)
        for name, fr in self.render().items():
            res.images.setdefault(name, []).append(fr)
