"""What the emulator drives: a joint-level UR3 plant.

:class:`EmulatorPlant` is the small protocol the controller core needs. Two implementations:

- :class:`TwinPlant` (the default): the twin's PyBullet UR3 (:class:`metadp_deploy.sim.plant.UR3Plant`) with
its
  Robotiq-like gripper, stepping the twin's world. It can wrap a plant that a task scene already built, so
  the emulator stands in front of the very arm the task, the cameras and the capture tools use.
- :class:`KinematicPlant` (fast option, no PyBullet): the arm follows the commanded joints exactly (an ideal
  position servo), forward kinematics from its DH table plus the same TCP offset as the twin, and a
  gripper that moves at the commanded speed with no objects. Use it for protocol tests and benchmarks of the
  client where physics does not matter.

Both take the arm's DH table (:class:`~metadp_deploy.motion.ik.DHParameters`, the nominal UR3 by default):
it is the "true" arm, whose forward kinematics give the reported TCP pose, and the table the controller
publishes in its primary-interface KinematicsInfo (as a real controller publishes its factory calibration).
Both solve IK with the project's one UR IK, :func:`metadp_deploy.motion.ik.ur_closest_ik`.

Every method is called from the emulator's control thread while it holds :attr:`EmulatorPlant.lock`;
other threads (a camera renderer in the same world) take the same lock.
"""

from __future__ import annotations

import threading
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from metadp_deploy.motion.ik import UR3_DH, DHParameters, ur_closest_ik
from metadp_deploy.robots.ur._geometry import matrix_to_quat
from metadp_deploy.robots.ur.constants import UR3_JOINT_LOWER, UR3_JOINT_UPPER, UR3_VELOCITY_LIMITS
from metadp_deploy.sim import ur3_model

__all__ = ["UR3_HOME", "EmulatorPlant", "KinematicPlant", "TwinPlant", "make_plant"]

#: Home pose used when the caller gives none (tool pointing down in front of the base), rad.
UR3_HOME = np.array([0.0, -1.7, 1.8, -1.671, -1.5708, 0.0])
#: TCP offset of the twin's gripper along flange z, metres (the kinematic plant uses the twin's value).
DEFAULT_TCP_OFFSET_Z = float(ur3_model.TCP_OFFSET_Z)


class EmulatorPlant(Protocol):
    """A 6-joint arm with a Robotiq-like gripper, stepped by the emulator.

    Units: rad, rad/s, metres, seconds. Poses ``(7,)`` ``[x, y, z, qx, qy, qz, qw]`` in the robot base frame.
    """

    lock: threading.RLock
    #: the arm's true DH table (published in KinematicsInfo)
    dh: DHParameters
    lower: NDArray[np.float64]
    upper: NDArray[np.float64]
    velocity_limits: NDArray[np.float64]

    def command(self, q: NDArray[np.float64], qd: NDArray[np.float64]) -> None:
        """Joint position ``q`` to reach at the end of the next :meth:`step`, with velocity ``qd`` there."""

    def step(self, dt: float) -> None:
        """Advance by ``dt`` seconds."""

    def joint_positions(self) -> NDArray[np.float64]:
        """``(6,)`` measured joint positions."""

    def joint_velocities(self) -> NDArray[np.float64]:
        """``(6,)`` measured joint velocities."""

    def tcp_pose(self) -> NDArray[np.float64]:
        """``(7,)`` measured TCP pose."""

    def tcp_velocity(self) -> NDArray[np.float64]:
        """``(6,)`` TCP twist (linear m/s, angular rad/s)."""

    def fk(self, q: NDArray[np.float64]) -> NDArray[np.float64]:
        """``(4, 4)`` ``T_base_tcp`` for joints ``q``."""

    def ik(self, t_base_tcp: NDArray[np.float64], q_near: NDArray[np.float64]) -> NDArray[np.float64] | None:
        """Joints reaching ``t_base_tcp`` closest to ``q_near``, or None."""

    def teleport(self, q: NDArray[np.float64]) -> None:
        """Put the arm at ``q`` at rest (scene set-up)."""

    def gripper_command(self, position: int, speed: int, force: int) -> None:
        """Robotiq registers: position 0 (open) … 255 (closed), speed and force 0 … 255."""

    def gripper_position(self) -> int:
        """Measured opening as a Robotiq position 0 … 255."""

    def gripper_object_status(self) -> int:
        """Robotiq ``gOBJ``: 0 moving, 1 stopped on an object while opening, 2 while closing, 3 at target."""

    def close(self) -> None:
        """Release resources (the world, if the plant owns it)."""


class KinematicPlant:
    """An ideal UR3: joints equal the command after each step (see the module docstring).

    Args:
        q0: ``(6,)`` initial joints (default :data:`UR3_HOME`).
        tcp_offset_z: TCP along the flange z axis, metres.
        dh: the arm's DH table (nominal UR3 by default).
    """

    def __init__(
        self,
        q0: NDArray[np.float64] | None = None,
        *,
        tcp_offset_z: float = DEFAULT_TCP_OFFSET_Z,
        dh: DHParameters = UR3_DH,
    ) -> None:
        if not isinstance(dh, DHParameters):
            raise TypeError(f"dh: expected DHParameters, got {type(dh).__name__}")
        self.dh = dh
        self.lock = threading.RLock()
        self.lower = UR3_JOINT_LOWER.copy()
        self.upper = UR3_JOINT_UPPER.copy()
        self.velocity_limits = UR3_VELOCITY_LIMITS.copy()
        self._q = (UR3_HOME if q0 is None else np.asarray(q0, dtype=np.float64)).copy()
        self._qd = np.zeros(6)
        self._cmd_q = self._q.copy()
        self._cmd_qd = np.zeros(6)
        self._tcp = np.eye(4)
        self._tcp[2, 3] = tcp_offset_z
        self._tcp_inv = np.linalg.inv(self._tcp)
        self._grip_pos = 0.0
        self._grip_target = 0
        self._grip_speed = 255
        self._twist = np.zeros(6)

    def command(self, q: NDArray[np.float64], qd: NDArray[np.float64]) -> None:
        self._cmd_q = np.asarray(q, dtype=np.float64).copy()
        self._cmd_qd = np.asarray(qd, dtype=np.float64).copy()

    def step(self, dt: float) -> None:
        before = self.fk(self._q)
        self._q = self._cmd_q.copy()
        self._qd = self._cmd_qd.copy()
        after = self.fk(self._q)
        self._twist = np.concatenate([(after[:3, 3] - before[:3, 3]) / dt, np.zeros(3)])
        # Robotiq-like finger motion: full stroke in 0.7 s at speed 255, 7 s at speed 0.
        rate = 255.0 / (0.7 + 6.3 * (1.0 - self._grip_speed / 255.0)) * dt
        diff = self._grip_target - self._grip_pos
        self._grip_pos += max(-rate, min(rate, diff))

    def joint_positions(self) -> NDArray[np.float64]:
        return self._q.copy()

    def joint_velocities(self) -> NDArray[np.float64]:
        return self._qd.copy()

    def fk(self, q: NDArray[np.float64]) -> NDArray[np.float64]:
        return self.dh.forward(q) @ self._tcp

    def ik(self, t_base_tcp: NDArray[np.float64], q_near: NDArray[np.float64]) -> NDArray[np.float64] | None:
        t = np.asarray(t_base_tcp, dtype=np.float64) @ self._tcp_inv
        return ur_closest_ik(self.dh, t, q_near, self.lower, self.upper)

    def tcp_pose(self) -> NDArray[np.float64]:
        t = self.fk(self._q)
        return np.concatenate([t[:3, 3], matrix_to_quat(t[:3, :3])])

    def tcp_velocity(self) -> NDArray[np.float64]:
        return self._twist.copy()

    def teleport(self, q: NDArray[np.float64]) -> None:
        self._q = np.asarray(q, dtype=np.float64).copy()
        self._cmd_q = self._q.copy()
        self._qd = np.zeros(6)
        self._cmd_qd = np.zeros(6)

    def gripper_command(self, position: int, speed: int, force: int) -> None:
        self._grip_target = int(position)
        self._grip_speed = int(speed)

    def gripper_position(self) -> int:
        return round(self._grip_pos)

    def gripper_object_status(self) -> int:
        return 3 if abs(self._grip_pos - self._grip_target) < 0.5 else 0

    def close(self) -> None:
        pass


class TwinPlant:
    """The twin's PyBullet UR3 behind the emulator.

    Args:
        arm: an existing :class:`metadp_deploy.sim.plant.UR3Plant` (e.g. inside a task scene); if None, a new
            world with a bare UR3 at ``q0`` is created and owned (closed by :meth:`close`).
        q0: initial joints for a new arm.
        lock: the lock that guards the arm's PyBullet client; pass the one other users of the world share.
        gui: open the new world in PyBullet's GUI window (needs a display).
        dh: the DH table of a new arm (nominal UR3 by default); an existing ``arm`` brings its own.
    """

    def __init__(
        self,
        arm: object | None = None,
        *,
        q0: NDArray[np.float64] | None = None,
        lock: threading.RLock | None = None,
        gui: bool = False,
        dh: DHParameters | None = None,
    ) -> None:
        from metadp_deploy.sim.plant import UR3Plant
        from metadp_deploy.sim.world import SimConfig, SimWorld

        self._owns_world = arm is None
        if arm is None:
            world = SimWorld(SimConfig(gui=gui))
            arm = UR3Plant(world, q0=UR3_HOME if q0 is None else q0, dh=UR3_DH if dh is None else dh)
        if not isinstance(arm, UR3Plant):
            raise TypeError(
                f"TwinPlant: arm must be a metadp_deploy.sim.plant.UR3Plant, got {type(arm).__name__}"
            )
        if dh is not None and dh != arm.dh:
            raise ValueError("TwinPlant: dh differs from the DH table of the given arm")
        self.arm = arm
        self.dh = arm.dh
        self.world = arm.world
        self.lock = lock or threading.RLock()
        self.lower = np.asarray(arm.lower, dtype=np.float64).copy()
        self.upper = np.asarray(arm.upper, dtype=np.float64).copy()
        self.velocity_limits = np.asarray(arm.velocity_limits, dtype=np.float64).copy()
        self._robotiq = (0, 255, 150)

    def command(self, q: NDArray[np.float64], qd: NDArray[np.float64]) -> None:
        # The controller clips to the limits before calling; clip again for float round-off at the bounds.
        self.arm.set_joint_position_target(
            np.clip(q, self.lower, self.upper), np.clip(qd, -self.velocity_limits, self.velocity_limits)
        )

    def step(self, dt: float) -> None:
        self.arm.step(dt)

    def joint_positions(self) -> NDArray[np.float64]:
        return np.asarray(self.arm.joint_positions(), dtype=np.float64)

    def joint_velocities(self) -> NDArray[np.float64]:
        return np.asarray(self.arm.joint_velocities(), dtype=np.float64)

    def tcp_pose(self) -> NDArray[np.float64]:
        return np.asarray(self.arm.tcp_pose(), dtype=np.float64)

    def tcp_velocity(self) -> NDArray[np.float64]:
        return np.asarray(self.arm.tcp_velocity(), dtype=np.float64)

    def fk(self, q: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.asarray(self.arm.fk(q), dtype=np.float64)

    def ik(self, t_base_tcp: NDArray[np.float64], q_near: NDArray[np.float64]) -> NDArray[np.float64] | None:
        return self.arm.ik(t_base_tcp, q_near)

    def teleport(self, q: NDArray[np.float64]) -> None:
        self.arm.reset_joints(q)

    def gripper_command(self, position: int, speed: int, force: int) -> None:
        self.arm.gripper.command_robotiq(int(position), int(speed), int(force))

    def gripper_position(self) -> int:
        return int(self.arm.gripper.robotiq_position)

    def gripper_object_status(self) -> int:
        return int(self.arm.gripper.status)

    def close(self) -> None:
        if self._owns_world:
            self.world.close()


def make_plant(
    kind: str, q0: NDArray[np.float64] | None = None, *, dh: DHParameters | None = None
) -> EmulatorPlant:
    """``"twin"`` (PyBullet, default) or ``"kinematic"`` (fast, no physics), with DH table ``dh`` (nominal
    UR3 by default)."""
    if kind == "twin":
        return TwinPlant(q0=q0, dh=dh)
    if kind == "kinematic":
        return KinematicPlant(q0, dh=UR3_DH if dh is None else dh)
    raise ValueError(f"plant: expected 'twin' or 'kinematic', got {kind!r}")
