"""Tasks: one short expert episode each (keyframes, labels, success), bad input, the oracle can fail."""

from __future__ import annotations

import numpy as np
import pytest

from metadp_deploy.sim.env import TwinEnv
from metadp_deploy.sim.tasks import TASK_NAMES, task_class
from metadp_deploy.sim.world import SceneError

pytestmark = pytest.mark.sim

SCHEDULES = {
    "peg-insertion": ["pre-grasp", "grasp", "raise", "pre-release", "release"],
    "square-peg": ["pre-grasp", "grasp", "raise", "pre-release", "release"],
    "open-drawer": ["pre-grasp", "grasp", "pull"],
    "stack-blocks": ["pre-grasp", "grasp", "raise", "pre-release", "release"] * 2,  # variation 0: 2 blocks
}


@pytest.mark.parametrize("task", TASK_NAMES)
def test_expert_episode_succeeds(task: str) -> None:
    with TwinEnv(task) as env:
        instructions = env.reset(seed=11, variation=0)
        assert instructions and all(isinstance(s, str) and s for s in instructions)
        assert not env.success()  # nothing done yet
        images = task != "stack-blocks"  # its 11 keyframes x 4 cameras add little over the other tasks
        result = env.run_expert(images=images)
        assert result.error is None and result.success
        assert result.collisions == []  # collision-free: only the fingers touch objects
        assert env.success()
        assert result.labels == SCHEDULES[task]
        assert len(result.keyframes) == len(result.labels) + 1 and result.keyframes[0] == 0
        assert result.image_frames == (result.keyframes if images else [])
        qd = np.stack(result.qd)
        # keyframes are at rest (zero joint velocity within the PerAct threshold) ...
        assert np.abs(qd[result.keyframes[1:]]).max() < 0.1
        # ... and the motion in between is continuous at the control rate, within the speed limits
        q = np.stack(result.q)
        step = np.abs(np.diff(q, axis=0)).max(axis=0)
        assert np.all(step <= env.robot.plant.velocity_limits * env.robot.period)
        assert len(result.images) == (len(env.cameras) if images else 0)
        for cam, frames in result.images.items():
            assert len(frames) == len(result.keyframes), cam
        if images:
            episode = result.to_episode(f"{task}-test")
            assert episode.num_keyframes == len(result.keyframes)
            assert episode.labels == tuple(SCHEDULES[task])
            assert episode.camera_names == tuple(c.name for c in env.cameras)


def test_variations_instructions_differ() -> None:
    with TwinEnv("square-peg") as env:
        seen = {env.reset(seed=0, variation=v)[0] for v in range(env.task.num_variations)}
        assert len(seen) == env.task.num_variations
    assert task_class("stack-blocks").num_variations == 15
    assert task_class("open-drawer").num_variations == 3


def test_bad_task_robot_variation_and_overlap() -> None:
    with pytest.raises(ValueError, match="unknown task 'fold-laundry'"):
        TwinEnv("fold-laundry")
    with pytest.raises(ValueError, match="defined for 'sim-ur3', got 'sim-panda'"):
        TwinEnv("peg-insertion", robot="sim-panda")
    with pytest.raises(ValueError, match="unknown rig"):
        TwinEnv("peg-insertion", rig="kinect")
    with TwinEnv("peg-insertion") as env:
        with pytest.raises(ValueError, match=r"has variations 0..0, got 3"):
            env.reset(seed=0, variation=3)
        with pytest.raises(ValueError, match="seed"):
            env.reset(seed=-1)
        env.reset(seed=0)
        peg = env.world.body_pose(env.task.bodies["peg"])
        fixture = env.world.body_pose(env.task.bodies["fixture"])
        on_top = np.array([*fixture[:2], peg[2], *peg[3:]])
        with pytest.raises(SceneError, match="'fixture' and 'peg' overlap"):
            env.reset(seed=0, object_poses={"peg": on_top})
        with pytest.raises(ValueError, match="unknown object"):
            env.reset(seed=0, object_poses={"teapot": peg})
        # the twin keeps running after refused scenes
        env.reset(seed=1)
        assert env.run_expert(images=False).success


def test_scenes_are_seeded() -> None:
    with TwinEnv("stack-blocks") as env:
        env.reset(seed=5, variation=4)
        a = env.task.describe()
        env.reset(seed=6, variation=4)
        b = env.task.describe()
        env.reset(seed=5, variation=4)
        c = env.task.describe()
    assert a == c and a != b


def test_oracle_rejects_a_dropped_peg() -> None:
    with TwinEnv("peg-insertion") as env:
        env.reset(seed=2)
        expert = env.task.expert()
        from metadp_deploy.sim.expert import execute_keypose

        frames: list[object] = []
        for _ in range(3):  # pre-grasp, grasp, raise
            execute_keypose(env.robot, next(expert), frames.append)
        env.robot.set_gripper(True)  # drop it next to the hole
        for _ in range(150):
            env.robot.wait_state()
        assert not env.success()
