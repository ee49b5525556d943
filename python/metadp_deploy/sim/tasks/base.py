"""The task interface: seeded scenes with variations, instructions, a scripted expert and a success oracle.

A task lives in a :class:`~metadp_deploy.sim.world.SimWorld` next to its robot plant::

    task = make_task("peg-insertion", world, plant)
    task.reset(seed=3, variation=0)            # objects placed at random (seeded); robot at home
    task.instructions                          # ("insert the peg into the hole", ...)
    for kp in task.expert():                   # keyposes, computed one at a time from the live scene
        execute_keypose(robot, kp, on_frame)
    task.success()                             # the oracle

Stage labels (the meta-manipulation label m^n of the stage from keyframe n to n + 1) come from the data
layer's ``meta_labels.toml`` through :meth:`Task.stage_label`; the expert's keypose ``n + 1`` carries the
label of stage ``n``.
"""

from __future__ import annotations

import abc
import logging
import math
from collections.abc import Iterator, Mapping, Sequence
from typing import ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from metadp_deploy.sim.diagnosis import Diagnosis
from metadp_deploy.sim.expert import Keypose
from metadp_deploy.sim.plant import PANDA_HOME, UR3_HOME, ArmPlant
from metadp_deploy.sim.world import SceneError, SimWorld, pose_to_matrix

logger = logging.getLogger(__name__)

__all__ = ["Task", "yaw_quat"]


def yaw_quat(yaw: float) -> tuple[float, float, float, float]:
    """Quaternion (xyzw) of a rotation by ``yaw`` rad about world z."""
    return (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))


def body_yaw(pose: NDArray[np.float64]) -> float:
    """Yaw of a body pose (rotation of its x axis about world z), rad."""
    R = pose_to_matrix(pose)[:3, :3]
    return math.atan2(R[1, 0], R[0, 0])


def tilt(pose: NDArray[np.float64]) -> float:
    """Angle between a body's z axis and world z, rad."""
    R = pose_to_matrix(pose)[:3, :3]
    return math.acos(max(-1.0, min(1.0, float(R[2, 2]))))


def wrap_symmetric(angle: float, period: float) -> float:
    """``angle`` reduced to ``[-period/2, period/2)`` (for objects with rotational symmetry)."""
    return (angle + period / 2) % period - period / 2


class Task(abc.ABC):
    """A twin task. Subclasses set the class attributes and implement the abstract methods.

    Args:
        world: the world (with a table at z = 0).
        plant: the robot plant the task is for (its ``name`` must equal :attr:`robot`).
    """

    #: task name, as in ``meta_labels.toml``
    name: ClassVar[str] = ""
    #: robot model: ``"ur3"`` or ``"panda"``
    robot: ClassVar[str] = ""
    #: number of variations (variation indices are 0 .. num_variations - 1)
    num_variations: ClassVar[int] = 1
    #: the labels of the stages whose target :meth:`grasp_offset` moves (the approach and the grasp): the
    #: demonstrations of a jittered expert name them in ``perturbed_labels`` (none: the offset is unused)
    grasp_labels: ClassVar[tuple[str, ...]] = ()
    #: world point the cameras look at, metres
    workspace_center: ClassVar[tuple[float, float, float]] = (0.5, 0.0, 0.05)
    #: maximum expert keyposes (to bound evaluation episodes)
    max_keyposes: ClassVar[int] = 25

    def __init__(self, world: SimWorld, plant: ArmPlant) -> None:
        if plant.name != self.robot:
            raise ValueError(
                f"task {self.name!r} is defined for the {self.robot!r}, got a {plant.name!r} plant"
            )
        self.world = world
        self.plant = plant
        self.bodies: dict[str, int] = {}
        self.variation = 0
        self.seed = 0
        #: expert grasp jitter, metres: the expert grasps up to this far (uniform in a disc) off the object's
        #: centre, so that demonstrations show the object held off-centre and the expert's placement
        #: correcting it (demonstration generation only; 0 everywhere else)
        self.grasp_jitter = 0.0
        self._reset_done = False

    # ---- scene ----------------------------------------------------------------------------------------
    @property
    def home(self) -> NDArray[np.float64]:
        """Joint positions the robot starts each episode at."""
        return (UR3_HOME if self.robot == "ur3" else PANDA_HOME).copy()

    def reset(
        self, seed: int, variation: int = 0, *, object_poses: Mapping[str, ArrayLike] | None = None
    ) -> None:
        """Remove the previous objects, put the robot home and build a new seeded scene.

        Args:
            seed: random seed of the object placement.
            variation: variation index, ``0 <= variation < num_variations``.
            object_poses: optional ``{object name: (7,) pose}`` overrides of the sampled poses.

        Raises:
            ValueError: variation out of range, unknown object name.
            SceneError: objects overlap (or cannot be placed apart).
        """
        if isinstance(variation, bool) or not isinstance(variation, int | np.integer):
            raise ValueError(f"variation: expected an int, got {variation!r}")
        if not 0 <= int(variation) < self.num_variations:
            raise ValueError(
                f"variation: task {self.name!r} has variations 0..{self.num_variations - 1}, got {variation}"
            )
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
            raise ValueError(f"seed: expected an int >= 0, got {seed!r}")
        for body in self.bodies.values():
            self.world.remove_body(body)
        self.bodies = {}
        self.variation = int(variation)
        self.seed = int(seed)
        self.plant.reset_joints(self.home)
        self.plant.gripper.reset()
        rng = np.random.default_rng([self.seed, self.variation, 7919])
        overrides = dict(object_poses or {})
        self._build(rng, overrides)
        unknown = sorted(set(overrides) - set(self.bodies))
        if unknown:
            raise ValueError(
                f"object_poses: unknown object(s) {unknown}; this task has {sorted(self.bodies)}"
            )
        self._check_overlaps()
        # let objects settle on the table
        for _ in range(int(0.2 / self.world.physics_dt)):
            self.world.step()
        #: every object's pose once settled at the start of the episode (ground truth for failure analysis)
        self.start_poses = {k: self.world.body_pose(v) for k, v in self.bodies.items()}
        self._reset_done = True

    def _pose(
        self, overrides: Mapping[str, ArrayLike], name: str, sampled: Sequence[float]
    ) -> NDArray[np.float64]:
        if name in overrides:
            arr = np.asarray(overrides[name], dtype=np.float64)
            if arr.shape != (7,) or not np.all(np.isfinite(arr)) or np.linalg.norm(arr[3:]) < 1e-6:
                raise ValueError(f"object_poses[{name!r}]: expected a finite (7,) pose, got {arr.tolist()}")
            return arr
        return np.asarray(sampled, dtype=np.float64)

    def _check_overlaps(self, margin: float = 0.0) -> None:
        names = list(self.bodies)
        for i, a in enumerate(names):
            for b in names[i + 1 :]:
                if self._may_touch(a, b):
                    continue
                if self.world.bodies_overlap(self.bodies[a], self.bodies[b], margin):
                    raise SceneError(f"task {self.name!r}: objects {a!r} and {b!r} overlap in this scene")
            if self.world.bodies_overlap(self.bodies[a], self.plant.body, 0.0):
                raise SceneError(f"task {self.name!r}: object {a!r} overlaps the robot")

    def _may_touch(self, a: str, b: str) -> bool:
        """Pairs of objects that are in contact by design (e.g. a part and its fixture)."""
        return False

    @staticmethod
    def sample_positions(
        rng: np.random.Generator,
        n: int,
        low: Sequence[float],
        high: Sequence[float],
        min_dist: float,
        *,
        taken: Sequence[NDArray[np.float64]] = (),
        tries: int = 2000,
    ) -> list[NDArray[np.float64]]:
        """``n`` xy positions in the box ``low..high`` at least ``min_dist`` apart (and from ``taken``)."""
        out: list[NDArray[np.float64]] = []
        lo, hi = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
        for _ in range(tries):
            if len(out) == n:
                break
            p = rng.uniform(lo, hi)
            if all(np.linalg.norm(p - o) >= min_dist for o in [*taken, *out]):
                out.append(p)
        if len(out) < n:
            raise SceneError(
                f"could not place {n} objects {min_dist} m apart in {lo.tolist()}..{hi.tolist()}"
            )
        return out

    def grasp_offset(self) -> NDArray[np.float64]:
        """The expert's grasp offset of this episode, ``(2,)`` metres in the world's x and y.

        Zero unless :attr:`grasp_jitter` is set; otherwise drawn uniformly in a disc of that radius from the
        episode's seed and variation (the same scene gives the same offset).
        """
        if not math.isfinite(self.grasp_jitter) or self.grasp_jitter < 0:
            raise ValueError(f"grasp_jitter: expected a distance >= 0 in metres, got {self.grasp_jitter!r}")
        if self.grasp_jitter == 0.0:
            return np.zeros(2)
        rng = np.random.default_rng([self.seed, self.variation, 104729])
        r = self.grasp_jitter * math.sqrt(float(rng.uniform()))
        a = float(rng.uniform(-math.pi, math.pi))
        return np.array([r * math.cos(a), r * math.sin(a)])

    def _require_reset(self) -> None:
        if not self._reset_done:
            raise RuntimeError(f"task {self.name!r}: call reset(seed, variation) first")

    # ---- labels ---------------------------------------------------------------------------------------
    def stage_label(self, stage: int) -> str:
        """Label of stage ``stage`` (from keyframe ``stage`` to ``stage + 1``), from ``meta_labels.toml``."""
        from metadp_deploy.data.labels import load_meta_labels

        return load_meta_labels().schedule(self.name).label_at(stage)

    # ---- to implement ---------------------------------------------------------------------------------
    @abc.abstractmethod
    def _build(self, rng: np.random.Generator, overrides: Mapping[str, ArrayLike]) -> None:
        """Create the objects of the current variation into ``self.bodies``."""

    @property
    @abc.abstractmethod
    def instructions(self) -> tuple[str, ...]:
        """Language instructions of the current variation (the first is the canonical one)."""

    @abc.abstractmethod
    def expert(self) -> Iterator[Keypose]:
        """The scripted expert's keyposes, computed one at a time from the live scene."""

    @abc.abstractmethod
    def success(self) -> bool:
        """The success oracle for the current scene state."""

    def ground_truth(self) -> dict[str, float] | None:
        """Twin-only measurements of the task's state for failure analysis (``sim.diagnosis``), or None for a
        task without a model of its failures. Never an input of the policy or the runtime."""
        return None

    def diagnose(self, trace: Sequence[dict[str, float]], success: bool) -> Diagnosis | None:
        """Why an episode ended as it did, from its :meth:`ground_truth` trace (None without a model)."""
        return None

    def describe(self) -> dict[str, object]:
        """JSON-serialisable scene description (object poses, variation) for episode metadata."""
        return {
            "task": self.name,
            "variation": self.variation,
            "seed": self.seed,
            "objects": {k: self.world.body_pose(v).round(6).tolist() for k, v in self.bodies.items()},
        }
