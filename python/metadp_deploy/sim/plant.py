"""Joint-level robot plants: the UR3 (project URDF) and the Panda (pybullet_data), each with its gripper.

A plant is the physical robot in a :class:`~metadp_deploy.sim.world.SimWorld`, without any controller
protocol. A driver or an emulator sets joint targets, advances the world with :meth:`ArmPlant.step`, and
reads the joint state, the TCP pose and the gripper back::

    world = SimWorld()
    arm = UR3Plant(world)
    arm.set_joint_position_target(q_next)          # reached at the end of the next step
    arm.step(0.008)                                # 125 Hz control period (4 physics steps of 2 ms)
    q, qd = arm.joint_positions(), arm.joint_velocities()
    arm.gripper.command_robotiq(255, speed=255, force=150)   # close
    arm.gripper.object_detected

Commands are validated and refused with :class:`PlantCommandError` (a ``ValueError``) before anything is
applied: wrong shape, NaN/inf, position outside the joint limits, speed above the joint speed limit.
"""

from __future__ import annotations

import abc
import dataclasses
import enum
import logging
import math
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from metadp_deploy.motion.ik import UR3_DH, DHParameters, ur_closest_ik
from metadp_deploy.sim import ur3_model
from metadp_deploy.sim.world import SimWorld, pose_to_matrix

logger = logging.getLogger(__name__)

__all__ = [
    "PANDA_HOME",
    "UR3_HOME",
    "ArmPlant",
    "Gripper",
    "GripperSpec",
    "ObjectStatus",
    "PandaPlant",
    "PlantCommandError",
    "UR3Plant",
]

#: UR3 home: TCP at (-0.30, 0, 0.22) m pointing down (the DH model's arm points along -x at q = 0).
UR3_HOME = np.array([-0.3839, -1.6376, 1.4399, -1.3731, -1.5708, 1.1869])
#: Panda home: the usual ready pose (hand pointing down).
PANDA_HOME = np.array([0.0, -0.5, 0.0, -2.3, 0.0, 1.8, 0.785])


class PlantCommandError(ValueError):
    """A command to the plant was refused (nothing applied). The message names the argument."""


class ObjectStatus(enum.IntEnum):
    """Robotiq-style object detection status (``gOBJ``)."""

    MOVING = 0
    STOPPED_OPENING = 1  # fingers stopped on an object while opening
    STOPPED_CLOSING = 2  # fingers stopped on an object while closing (a grasp)
    AT_TARGET = 3  # fingers reached the requested position: no object


@dataclasses.dataclass(frozen=True)
class GripperSpec:
    """A parallel gripper with two prismatic fingers that each travel ``0..max_width/2``.

    Attributes:
        max_width: full opening, metres.
        speed_range: finger closing speed range (the width rate), m/s.
        force_range: grip force range, newtons.
        closed_is_high: finger joint value grows as the gripper closes (UR3 gripper) or opens (Panda).
    """

    max_width: float
    speed_range: tuple[float, float]
    force_range: tuple[float, float]
    closed_is_high: bool


ROBOTIQ_2F85 = GripperSpec(
    max_width=0.085, speed_range=(0.02, 0.15), force_range=(20.0, 235.0), closed_is_high=True
)
FRANKA_HAND = GripperSpec(
    max_width=0.08, speed_range=(0.01, 0.1), force_range=(5.0, 70.0), closed_is_high=False
)


class Gripper:
    """Position/speed/force control of a two-finger gripper, with Robotiq-like status.

    The fingers move symmetrically toward the target width at the commanded speed and push with the
    commanded force; when they stall before the target, :attr:`object_detected` becomes True.
    """

    def __init__(self, world: SimWorld, body: int, joints: Sequence[int], spec: GripperSpec) -> None:
        self.world = world
        self.body = body
        self.joints = tuple(joints)
        self.spec = spec
        self._target_width = spec.max_width
        self._setpoint_width = spec.max_width
        self._speed = spec.speed_range[1]
        self._force = 0.5 * (spec.force_range[0] + spec.force_range[1])
        self._closing = False
        self._stall_time = 0.0
        p = world.p
        for j in self.joints:
            p.changeDynamics(
                body,
                j,
                lateralFriction=2.0,
                spinningFriction=0.05,
                frictionAnchor=True,
                physicsClientId=world.client,
            )
            p.resetJointState(body, j, self._joint_value(spec.max_width), physicsClientId=world.client)
        # a mechanical coupling keeps the fingers symmetric (like the Robotiq linkage / Franka rack):
        # without it a grasped object drifts along the closing axis between two force-limited fingers
        gear = p.createConstraint(
            body,
            self.joints[0],
            body,
            self.joints[1],
            jointType=p.JOINT_GEAR,
            jointAxis=[1, 0, 0],
            parentFramePosition=[0, 0, 0],
            childFramePosition=[0, 0, 0],
            physicsClientId=world.client,
        )
        p.changeConstraint(gear, gearRatio=-1, erp=0.2, maxForce=1000, physicsClientId=world.client)
        world.add_substep_hook(self._on_substep)

    # ---- conversions ----------------------------------------------------------------------------------
    def _joint_value(self, width: float) -> float:
        half = width / 2
        return self.spec.max_width / 2 - half if self.spec.closed_is_high else half

    def _width_of(self, joint_value: float) -> float:
        return (self.spec.max_width - 2 * joint_value) if self.spec.closed_is_high else 2 * joint_value

    def reset(self) -> None:
        """Teleport the fingers fully open and make "open" the current command (scene set-up)."""
        for j in self.joints:
            self.world.p.resetJointState(
                self.body, j, self._joint_value(self.spec.max_width), 0.0, physicsClientId=self.world.client
            )
        self._target_width = self._setpoint_width = self.spec.max_width
        self._closing = False
        self._stall_time = 0.0

    # ---- commands -------------------------------------------------------------------------------------
    def command(self, width: float, *, speed: float | None = None, force: float | None = None) -> None:
        """Move the fingers to ``width`` metres at ``speed`` m/s, gripping with ``force`` N.

        Raises PlantCommandError (nothing applied) for a value out of range or not finite.
        """
        if not (
            isinstance(width, int | float) and math.isfinite(width) and 0.0 <= width <= self.spec.max_width
        ):
            raise PlantCommandError(f"gripper width: expected 0..{self.spec.max_width} m, got {width!r}")
        lo_s, hi_s = self.spec.speed_range
        lo_f, hi_f = self.spec.force_range
        if speed is not None and not (math.isfinite(speed) and lo_s <= speed <= hi_s):
            raise PlantCommandError(f"gripper speed: expected {lo_s}..{hi_s} m/s, got {speed!r}")
        if force is not None and not (math.isfinite(force) and lo_f <= force <= hi_f):
            raise PlantCommandError(f"gripper force: expected {lo_f}..{hi_f} N, got {force!r}")
        same = (
            abs(width - self._target_width) < 1e-9
            and (speed is None or speed == self._speed)
            and (force is None or force == self._force)
        )
        if same:
            return  # a repeated command (e.g. sent every control cycle) keeps the motion and its status
        self._closing = width < self.width - 1e-4 or (width < self._target_width)
        self._target_width = float(width)
        if speed is not None:
            self._speed = float(speed)
        if force is not None:
            self._force = float(force)
        self._setpoint_width = self.width
        self._stall_time = 0.0

    def command_robotiq(self, position: int, speed: int = 255, force: int = 150) -> None:
        """Robotiq 2F register semantics: ``position`` 0 (open) .. 255 (closed), ``speed``/``force`` 0..255.

        Width = ``max_width · (1 − position/255)``; speed and force map linearly onto the spec's ranges.
        """
        for name, v in (("position", position), ("speed", speed), ("force", force)):
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or not 0 <= int(v) <= 255:
                raise PlantCommandError(f"gripper {name}: expected an integer 0..255, got {v!r}")
        lo_s, hi_s = self.spec.speed_range
        lo_f, hi_f = self.spec.force_range
        self.command(
            self.spec.max_width * (1.0 - int(position) / 255.0),
            speed=lo_s + (hi_s - lo_s) * int(speed) / 255.0,
            force=lo_f + (hi_f - lo_f) * int(force) / 255.0,
        )

    def open(self) -> None:
        """Open fully at the current speed and force."""
        self.command(self.spec.max_width)

    def close(self, force: float | None = None) -> None:
        """Close fully (stops on an object) with ``force`` N."""
        self.command(0.0, force=force)

    # ---- state ----------------------------------------------------------------------------------------
    @property
    def width(self) -> float:
        """The measured opening between the fingers, metres."""
        states = self.world.p.getJointStates(self.body, self.joints, physicsClientId=self.world.client)
        width = 0.5 * (self._width_of(states[0][0]) + self._width_of(states[1][0]))
        return float(min(max(width, 0.0), self.spec.max_width))

    @property
    def target_width(self) -> float:
        """The commanded opening, metres."""
        return self._target_width

    @property
    def robotiq_position(self) -> int:
        """The measured opening as a Robotiq position 0 (open) .. 255 (closed)."""
        return round(255 * (1.0 - self.width / self.spec.max_width))

    @property
    def is_moving(self) -> bool:
        """Fingers still travelling toward the target (not stalled, not arrived)."""
        return self.status == ObjectStatus.MOVING

    @property
    def status(self) -> ObjectStatus:
        """Robotiq-like ``gOBJ`` object status."""
        if abs(self.width - self._target_width) < 1.5e-3:
            return ObjectStatus.AT_TARGET
        if self._stall_time >= 0.05:
            return ObjectStatus.STOPPED_CLOSING if self._closing else ObjectStatus.STOPPED_OPENING
        return ObjectStatus.MOVING

    @property
    def object_detected(self) -> bool:
        """True when the fingers stopped on an object (Robotiq OBJ 1 or 2)."""
        return self.status in (ObjectStatus.STOPPED_CLOSING, ObjectStatus.STOPPED_OPENING)

    @property
    def force(self) -> float:
        """The commanded grip force, newtons."""
        return self._force

    # ---- physics --------------------------------------------------------------------------------------
    def _on_substep(self, _frac: float) -> None:
        dt = self.world.physics_dt
        step = self._speed * dt
        diff = self._target_width - self._setpoint_width
        self._setpoint_width += float(np.clip(diff, -step, step))
        p = self.world.p
        target = self._joint_value(self._setpoint_width)
        for j in self.joints:
            p.setJointMotorControl2(
                self.body,
                j,
                p.POSITION_CONTROL,
                targetPosition=target,
                force=self._force,
                maxVelocity=max(self._speed, 0.05),
                physicsClientId=self.world.client,
            )
        arrived_setpoint = abs(self._setpoint_width - self._target_width) < 1e-9
        states = p.getJointStates(self.body, self.joints, physicsClientId=self.world.client)
        vel = max(abs(st[1]) for st in states)
        width = min(
            max(0.5 * (self._width_of(states[0][0]) + self._width_of(states[1][0])), 0.0), self.spec.max_width
        )
        if arrived_setpoint and vel < 0.005 and abs(width - self._target_width) >= 1.5e-3:
            self._stall_time += dt
        elif not arrived_setpoint:
            # still ramping: a finger that lags far behind the setpoint has stalled on something
            lag = abs(width - self._setpoint_width)
            self._stall_time = self._stall_time + dt if (lag > 4e-3 and vel < 0.005) else 0.0
            if self._stall_time > 0.05:
                self._setpoint_width = self._target_width


class ArmPlant(abc.ABC):
    """A fixed-base arm with a gripper in a :class:`SimWorld`, commanded by joint targets.

    Subclasses load the model and set the joint indices, limits and TCP link.

    Control: :meth:`set_joint_position_target` (position servo with velocity feed-forward, reached at
    the end of the next :meth:`step`), :meth:`set_joint_velocity_target` (joint speed control), or
    :meth:`hold` (hold the current position). Between calls the last command is kept.
    """

    name = "arm"
    dof = 6
    #: joint position gain of PyBullet's position motor (fraction of the error corrected per step)
    position_gain = 0.6
    velocity_gain = 1.0

    def __init__(
        self, world: SimWorld, body: int, joints: Sequence[int], tcp_link: int, flange_link: int
    ) -> None:
        self.world = world
        self.body = body
        self.joints = tuple(joints)
        self.tcp_link = tcp_link
        self.flange_link = flange_link
        self.lower = np.zeros(self.dof)
        self.upper = np.zeros(self.dof)
        self.velocity_limits = np.zeros(self.dof)
        self.effort_limits = np.zeros(self.dof)
        self._mode = "position"
        self._q_from = self.joint_positions()
        self._q_to = self._q_from.copy()
        self._qd_ff = np.zeros(self.dof)
        self._qd_cmd = np.zeros(self.dof)
        self._q_virtual = self._q_from.copy()
        self._has_ff = False
        self._period = world.physics_dt
        self.gripper: Gripper
        world.add_substep_hook(self._on_substep)

    # ---- validation -----------------------------------------------------------------------------------
    def _vector(self, name: str, value: ArrayLike) -> NDArray[np.float64]:
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise PlantCommandError(
                f"{self.name} {name}: expected {self.dof} numbers, got {value!r}"
            ) from exc
        if arr.shape != (self.dof,):
            raise PlantCommandError(f"{self.name} {name}: expected shape ({self.dof},), got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise PlantCommandError(f"{self.name} {name}: contains NaN or inf: {arr.tolist()}")
        return arr

    def check_position(self, q: ArrayLike) -> NDArray[np.float64]:
        """Validate joint positions ``(dof,)`` rad against shape, finiteness and limits; return them."""
        arr = self._vector("joint position target", q)
        bad = np.nonzero((arr < self.lower) | (arr > self.upper))[0]
        if bad.size:
            j = int(bad[0])
            raise PlantCommandError(
                f"{self.name}: joint {j} target {arr[j]:.4f} rad is outside "
                f"[{self.lower[j]:.4f}, {self.upper[j]:.4f}]"
            )
        return arr

    def check_velocity(self, qd: ArrayLike, name: str = "joint velocity target") -> NDArray[np.float64]:
        """Validate joint velocities ``(dof,)`` rad/s against the speed limits; return them."""
        arr = self._vector(name, qd)
        bad = np.nonzero(np.abs(arr) > self.velocity_limits * (1 + 1e-9))[0]
        if bad.size:
            j = int(bad[0])
            raise PlantCommandError(
                f"{self.name}: joint {j} speed {arr[j]:.4f} rad/s exceeds its limit "
                f"{self.velocity_limits[j]:.4f}"
            )
        return arr

    # ---- commands -------------------------------------------------------------------------------------
    def set_joint_position_target(self, q: ArrayLike, qd: ArrayLike | None = None) -> None:
        """Servo to ``q`` ``(dof,)`` rad by the end of the next :meth:`step` (linear in between).

        Args:
            q: target joint positions, rad.
            qd: optional feed-forward joint velocity at the target, rad/s (default: the interpolation rate).
        """
        target = self.check_position(q)
        ff = None if qd is None else self.check_velocity(qd, "joint velocity feed-forward")
        self._q_from = self._q_to if self._mode == "position" else self.joint_positions()
        self._q_to = target
        self._qd_ff = np.zeros(self.dof) if ff is None else ff
        self._has_ff = ff is not None
        self._mode = "position"

    def set_joint_velocity_target(self, qd: ArrayLike) -> None:
        """Drive the joints at ``qd`` ``(dof,)`` rad/s until the next command (stops at the joint limits)."""
        self._qd_cmd = self.check_velocity(qd)
        if self._mode != "velocity":
            self._q_virtual = self.joint_positions()
        self._mode = "velocity"

    def hold(self) -> None:
        """Hold the current joint positions."""
        q = self.joint_positions()
        self._q_from = q
        self._q_to = q.copy()
        self._qd_ff = np.zeros(self.dof)
        self._has_ff = True
        self._mode = "position"

    def reset_joints(self, q: ArrayLike) -> None:
        """Teleport the arm to ``q`` (zero velocity) and hold there; for scene set-up, not for control."""
        target = self.check_position(q)
        for j, v in zip(self.joints, target, strict=True):
            self.world.p.resetJointState(self.body, j, float(v), 0.0, physicsClientId=self.world.client)
        self.hold()

    def step(self, dt: float) -> None:
        """Advance the world by ``dt`` seconds (a whole number of physics steps)."""
        n = self.world.substeps(dt)
        self._period = n * self.world.physics_dt
        self.world.step(dt)
        if self._mode == "position":
            self._q_from = self._q_to.copy()

    # ---- state ----------------------------------------------------------------------------------------
    def joint_positions(self) -> NDArray[np.float64]:
        """``(dof,)`` measured joint positions, rad."""
        states = self.world.p.getJointStates(self.body, self.joints, physicsClientId=self.world.client)
        return np.array([s[0] for s in states], dtype=np.float64)

    def joint_velocities(self) -> NDArray[np.float64]:
        """``(dof,)`` measured joint velocities, rad/s."""
        states = self.world.p.getJointStates(self.body, self.joints, physicsClientId=self.world.client)
        return np.array([s[1] for s in states], dtype=np.float64)

    def joint_torques(self) -> NDArray[np.float64]:
        """``(dof,)`` applied motor torques of the last physics step, N m."""
        states = self.world.p.getJointStates(self.body, self.joints, physicsClientId=self.world.client)
        return np.array([s[3] for s in states], dtype=np.float64)

    def tcp_pose(self) -> NDArray[np.float64]:
        """``(7,)`` TCP pose in the world (= robot base) frame, from the simulated link state."""
        return self.world.body_pose(self.body, self.tcp_link)

    def flange_pose(self) -> NDArray[np.float64]:
        """``(7,)`` flange pose in the world frame."""
        return self.world.body_pose(self.body, self.flange_link)

    def tcp_velocity(self) -> NDArray[np.float64]:
        """``(6,)`` TCP linear (m/s) and angular (rad/s) velocity in the world frame."""
        st = self.world.p.getLinkState(
            self.body,
            self.tcp_link,
            computeLinkVelocity=True,
            computeForwardKinematics=True,
            physicsClientId=self.world.client,
        )
        return np.array([*st[6], *st[7]], dtype=np.float64)

    @abc.abstractmethod
    def fk(self, q: ArrayLike) -> NDArray[np.float64]:
        """``T_base_tcp`` (4×4) for joint positions ``q`` (analytic where available)."""

    @abc.abstractmethod
    def ik(self, T_base_tcp: ArrayLike, q_near: ArrayLike) -> NDArray[np.float64] | None:
        """Joints that put the TCP at ``T_base_tcp`` (4×4), closest to ``q_near``; None if unreachable."""

    def ik_global(
        self, T_base_tcp: ArrayLike, q_near: ArrayLike, *, restarts: int = 48, keep: int = 4
    ) -> NDArray[np.float64] | None:
        """IK for a distant target: :meth:`ik` from ``q_near`` and from deterministic random seeds.

        Among the first ``keep`` solutions found, returns the one closest to ``q_near`` (None if none).
        """
        near = np.asarray(q_near, dtype=np.float64)
        rng = np.random.default_rng(1234)
        seeds = [near] + [rng.uniform(self.lower, self.upper) for _ in range(restarts)]
        found: list[NDArray[np.float64]] = []
        for seed in seeds:
            q = self.ik(T_base_tcp, seed)
            if q is not None:
                found.append(q)
                if len(found) >= keep:
                    break
        if not found:
            return None
        return min(found, key=lambda q: float(np.sum((q - near) ** 2)))

    # ---- physics --------------------------------------------------------------------------------------
    def _on_substep(self, frac: float) -> None:
        p = self.world.p
        period = self._period
        if self._mode == "position":
            target = self._q_from + (self._q_to - self._q_from) * frac
            vel = self._qd_ff if self._has_ff else (self._q_to - self._q_from) / period
        else:
            # integrate a virtual setpoint at the commanded speed (stops at the limits)
            self._q_virtual = np.clip(
                self._q_virtual + self._qd_cmd * self.world.physics_dt, self.lower, self.upper
            )
            target = self._q_virtual
            vel = np.where((target <= self.lower) | (target >= self.upper), 0.0, self._qd_cmd)
        p.setJointMotorControlArray(
            self.body,
            self.joints,
            p.POSITION_CONTROL,
            targetPositions=target.tolist(),
            targetVelocities=vel.tolist(),
            forces=(self.effort_limits * 4.0).tolist(),
            positionGains=[self.position_gain] * self.dof,
            velocityGains=[self.velocity_gain] * self.dof,
            physicsClientId=self.world.client,
        )


def _load_arm(world: SimWorld, path: Path) -> int:
    """Load a fixed-base arm URDF (inertia from the file, no link damping); returns the body id."""
    body = int(
        world.p.loadURDF(
            str(path),
            useFixedBase=True,
            flags=world.p.URDF_USE_INERTIA_FROM_FILE,
            physicsClientId=world.client,
        )
    )
    for j in range(world.p.getNumJoints(body, physicsClientId=world.client)):
        world.p.changeDynamics(body, j, linearDamping=0.0, angularDamping=0.0, physicsClientId=world.client)
    return body


def _joint_index(world: SimWorld, body: int) -> dict[str, int]:
    out: dict[str, int] = {}
    for j in range(world.p.getNumJoints(body, physicsClientId=world.client)):
        info = world.p.getJointInfo(body, j, physicsClientId=world.client)
        out[info[1].decode()] = j
        out["link:" + info[12].decode()] = j
    return out


class UR3Plant(ArmPlant):
    """The UR3 (CB3) with the Robotiq-2F-85-like gripper, base frame at the world origin.

    Kinematics: the arm is built from the DH table ``dh`` (the nominal UR3 by default; a perturbed table
    stands for a factory-calibrated arm whose true geometry departs from the nominal one). :meth:`fk` is that
    table's forward kinematics with the gripper's TCP offset; it equals the simulated link frames to
    PyBullet's float precision. :meth:`ik` is the project's UR IK
    (:func:`metadp_deploy.motion.ik.ur_closest_ik`) on the same table.

    Args:
        world: the world to load the arm into.
        q0: ``(6,)`` initial joints, rad (default :data:`UR3_HOME`).
        urdf: a URDF to load instead of the one generated from ``dh``.
        dh: the arm's DH table.
    """

    name = "ur3"
    dof = 6

    def __init__(
        self,
        world: SimWorld,
        *,
        q0: ArrayLike | None = None,
        urdf: Path | None = None,
        dh: DHParameters = UR3_DH,
    ) -> None:
        if not isinstance(dh, DHParameters):
            raise TypeError(f"dh: expected DHParameters, got {type(dh).__name__}")
        self.dh = dh
        if urdf is not None or dh == UR3_DH:
            path = urdf or ur3_model.urdf_path()
            if not path.is_file():
                raise FileNotFoundError(f"UR3 URDF not found: {path}")
            body = _load_arm(world, path)
        else:
            # PyBullet loads URDFs from files only: write this table's model to a temporary one.
            with tempfile.TemporaryDirectory(prefix="metadp-ur3-") as tmp:
                path = Path(tmp) / ur3_model.URDF_NAME
                path.write_text(ur3_model.build_urdf(dh))
                body = _load_arm(world, path)
        idx = _joint_index(world, body)
        joints = [idx[n] for n in ur3_model.JOINT_NAMES]
        super().__init__(world, body, joints, tcp_link=idx["link:tcp"], flange_link=idx["link:flange"])
        self.lower = ur3_model.JOINT_LOWER.copy()
        self.upper = ur3_model.JOINT_UPPER.copy()
        self.velocity_limits = ur3_model.VELOCITY_LIMITS.copy()
        self.effort_limits = ur3_model.EFFORT_LIMITS.copy()
        self.gripper = Gripper(
            world, body, [idx["left_finger_joint"], idx["right_finger_joint"]], ROBOTIQ_2F85
        )
        self._tcp = ur3_model.tcp_transform()
        self._tcp_inv = np.linalg.inv(self._tcp)
        self.reset_joints(UR3_HOME if q0 is None else q0)

    def fk(self, q: ArrayLike) -> NDArray[np.float64]:
        """``T_base_tcp`` (4×4) of the arm's DH table plus the gripper's TCP offset."""
        return ur3_model.dh_fk(np.asarray(q, dtype=np.float64), self.dh) @ self._tcp

    def fk_flange(self, q: ArrayLike) -> NDArray[np.float64]:
        """``T_base_flange`` (4×4) of the arm's DH table."""
        return ur3_model.dh_fk(np.asarray(q, dtype=np.float64), self.dh)

    def ik(self, T_base_tcp: ArrayLike, q_near: ArrayLike) -> NDArray[np.float64] | None:
        """Joints ``(6,)`` putting the TCP at ``T_base_tcp`` (4×4) closest to ``q_near``; None if unreachable.

        :func:`metadp_deploy.motion.ik.ur_closest_ik` on the arm's DH table within its joint limits.
        """
        t = np.asarray(T_base_tcp, dtype=np.float64)
        return ur_closest_ik(self.dh, t @ self._tcp_inv, q_near, self.lower, self.upper)


class PandaPlant(ArmPlant):
    """The Franka Panda of pybullet_data (``franka_panda/panda.urdf``) with its hand.

    The TCP is ``panda_grasptarget`` (0.105 m below the hand flange, between the fingertips).
    """

    name = "panda"
    dof = 7
    position_gain = 0.6

    def __init__(self, world: SimWorld, *, q0: ArrayLike | None = None) -> None:
        import pybullet_data

        urdf = Path(pybullet_data.getDataPath()) / "franka_panda" / "panda.urdf"
        body = _load_arm(world, urdf)
        idx = _joint_index(world, body)
        joints = [idx[f"panda_joint{i}"] for i in range(1, 8)]
        super().__init__(
            world, body, joints, tcp_link=idx["link:panda_grasptarget"], flange_link=idx["link:panda_link8"]
        )
        info = [world.p.getJointInfo(body, j, physicsClientId=world.client) for j in joints]
        self.lower = np.array([i[8] for i in info])
        self.upper = np.array([i[9] for i in info])
        self.velocity_limits = np.array([i[11] for i in info])
        self.effort_limits = np.array([i[10] for i in info])
        self.gripper = Gripper(
            world, body, [idx["panda_finger_joint1"], idx["panda_finger_joint2"]], FRANKA_HAND
        )
        self.reset_joints(PANDA_HOME if q0 is None else q0)

    def fk(self, q: ArrayLike) -> NDArray[np.float64]:
        """``T_base_tcp`` (4×4) for ``q`` (from PyBullet's kinematics; the arm is moved and restored)."""
        target = self.check_position(q)
        p, c = self.world.p, self.world.client
        saved = [p.getJointState(self.body, j, physicsClientId=c)[:2] for j in self.joints]
        for j, v in zip(self.joints, target, strict=True):
            p.resetJointState(self.body, j, float(v), physicsClientId=c)
        T = pose_to_matrix(self.world.body_pose(self.body, self.tcp_link))
        for j, (v, w) in zip(self.joints, saved, strict=True):
            p.resetJointState(self.body, j, v, w, physicsClientId=c)
        return T

    def ik(
        self, T_base_tcp: ArrayLike, q_near: ArrayLike, *, tol: float = 1e-4, max_iter: int = 150
    ) -> NDArray[np.float64] | None:
        """Damped-least-squares IK within the joint limits, started at ``q_near``.

        Uses PyBullet's Jacobian and forward kinematics (the arm is moved and restored). A small null-space
        pull keeps the solution near ``q_near``. Returns None when it does not converge to ``tol`` metres
        (and ~0.1°).
        """
        T = np.asarray(T_base_tcp, dtype=np.float64)
        q = np.clip(np.asarray(q_near, dtype=np.float64), self.lower + 1e-4, self.upper - 1e-4)
        p, c = self.world.p, self.world.client
        n_all = p.getNumJoints(self.body, physicsClientId=c)
        movable = [
            j for j in range(n_all) if p.getJointInfo(self.body, j, physicsClientId=c)[2] != p.JOINT_FIXED
        ]
        saved = {j: p.getJointState(self.body, j, physicsClientId=c)[:2] for j in movable}
        extra = [saved[j][0] for j in movable if j not in self.joints]
        cols = [movable.index(j) for j in self.joints]
        q0 = q.copy()
        ok = False
        try:
            for _ in range(max_iter):
                for j, v in zip(self.joints, q, strict=True):
                    p.resetJointState(self.body, j, float(v), physicsClientId=c)
                cur = pose_to_matrix(self.world.body_pose(self.body, self.tcp_link))
                e_pos = T[:3, 3] - cur[:3, 3]
                R_err = T[:3, :3] @ cur[:3, :3].T
                e_rot = 0.5 * np.array(
                    [R_err[2, 1] - R_err[1, 2], R_err[0, 2] - R_err[2, 0], R_err[1, 0] - R_err[0, 1]]
                )
                if np.trace(R_err) < -0.99:  # near 180°: push along any axis
                    e_rot = e_rot + np.array([0.0, 0.0, 1.0])
                if np.linalg.norm(e_pos) < tol and np.linalg.norm(e_rot) < 2e-3:
                    ok = True
                    break
                jl, ja = p.calculateJacobian(
                    self.body,
                    self.tcp_link,
                    [0.0, 0.0, 0.0],
                    [*q.tolist(), *extra],
                    [0.0] * len(movable),
                    [0.0] * len(movable),
                    physicsClientId=c,
                )
                J = np.vstack([np.asarray(jl)[:, cols], np.asarray(ja)[:, cols]])
                e = np.concatenate([e_pos, e_rot])
                lam2 = 1e-4
                JJt = J @ J.T + lam2 * np.eye(6)
                dq = J.T @ np.linalg.solve(JJt, e)
                # null space: stay near the seed
                N = np.eye(self.dof) - J.T @ np.linalg.solve(JJt, J)
                dq += N @ (0.1 * (q0 - q))
                step = float(np.max(np.abs(dq)))
                if step > 0.3:
                    dq *= 0.3 / step
                q = np.clip(q + dq, self.lower + 1e-4, self.upper - 1e-4)
        finally:
            for j, (v, w) in saved.items():
                p.resetJointState(self.body, j, v, w, physicsClientId=c)
        return q if ok else None
