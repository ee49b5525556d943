"""Twin robots: :class:`metadp_deploy.robots.base.Robot` on the PyBullet plants (UR3 and Panda).

``wait_state`` is the control clock. In lock-step mode (default) it advances the simulation by one control
period and returns the new state at once, so a control loop runs as fast as the CPU allows and is fully
deterministic. With ``realtime=True`` it also sleeps until one period of wall-clock time has passed since
the previous frame, like a real controller.

Example::

    with SimPanda() as robot:                      # own world with a table
        state = robot.wait_state()
        robot.servo_joints(state.q + 0.001)        # reached one control period later
        robot.set_gripper(False, force=40.0)       # close
"""

from __future__ import annotations

import logging
import math
import time
from typing import Self

import numpy as np
from numpy.typing import NDArray

from metadp_deploy.robots.base import (
    DeviceAlreadyConnectedError,
    DeviceNotConnectedError,
    GripperState,
    Robot,
    RobotCommandError,
    RobotState,
    StaleStateError,
)
from metadp_deploy.sim.plant import ArmPlant, PandaPlant, PlantCommandError, UR3Plant
from metadp_deploy.sim.world import SimConfig, SimWorld

logger = logging.getLogger(__name__)

__all__ = ["SIM_ROBOT_NAMES", "SimPanda", "SimRobot", "SimUR3", "make_sim_robot"]

SIM_ROBOT_NAMES = ("sim-ur3", "sim-panda")


class SimRobot(Robot):
    """A twin arm behind the common robot interface.

    Args:
        plant: the arm in its world.
        control_rate_hz: rate of ``wait_state`` frames; the period must be a whole number of physics steps.
        realtime: pace ``wait_state`` by the wall clock instead of returning at once.
        owns_world: close the world on :meth:`disconnect`.
        max_step_factor: a setpoint is refused when it moves a joint farther in one period than
            ``max_step_factor ×`` its speed limit allows (a jump the real controller would also reject).
    """

    def __init__(
        self,
        plant: ArmPlant,
        *,
        control_rate_hz: float,
        realtime: bool = False,
        owns_world: bool = False,
        max_step_factor: float = 1.5,
    ) -> None:
        if not (math.isfinite(control_rate_hz) and control_rate_hz > 0):
            raise ValueError(f"control_rate_hz: expected a positive rate, got {control_rate_hz}")
        self.plant = plant
        self.world = plant.world
        self.name = plant.name
        self.dof = plant.dof
        self.control_rate_hz = float(control_rate_hz)
        self.period = 1.0 / self.control_rate_hz
        self.world.substeps(self.period)  # raises if the period is not a whole number of physics steps
        self.realtime = realtime
        self._owns_world = owns_world
        self._max_step_factor = max_step_factor
        self._connected = False
        self._last_cmd: NDArray[np.float64] | None = None
        self._gripper_open = True
        self._last_wall = 0.0
        self._state: RobotState | None = None

    # ---- limits ---------------------------------------------------------------------------------------
    @property
    def joint_limits(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(lower, upper)`` joint limits, rad."""
        return self.plant.lower.copy(), self.plant.upper.copy()

    @property
    def joint_velocity_limits(self) -> NDArray[np.float64]:
        """``(dof,)`` joint speed limits, rad/s."""
        return self.plant.velocity_limits.copy()

    # ---- lifecycle ------------------------------------------------------------------------------------
    def __enter__(self) -> Self:
        self.connect()
        return self

    def connect(self) -> None:
        """Start the servo stream (holds the current pose)."""
        if self._connected:
            raise DeviceAlreadyConnectedError(f"{self}: already connected")
        if self.world.closed:
            raise DeviceNotConnectedError(f"{self}: the simulation world is closed")
        self._connected = True
        self.plant.hold()
        self._last_cmd = None
        self._last_wall = time.monotonic()
        self._state = self._make_state()

    def disconnect(self) -> None:
        """Stop streaming; closes the world when this robot created it. Safe to call twice."""
        self._connected = False
        if self._owns_world and not self.world.closed:
            self.world.close()

    @property
    def is_connected(self) -> bool:
        """Whether the robot is connected."""
        return self._connected

    def _require(self) -> None:
        if not self._connected:
            raise DeviceNotConnectedError(f"{self}: not connected (call connect() first)")

    # ---- state ----------------------------------------------------------------------------------------
    def _make_state(self) -> RobotState:
        g = self.plant.gripper
        return RobotState(
            timestamp=time.monotonic(),
            q=self.plant.joint_positions(),
            qd=self.plant.joint_velocities(),
            tcp_pose=self.plant.tcp_pose(),
            gripper=GripperState(
                width=g.width, is_open=self._gripper_open, object_detected=g.object_detected
            ),
            controller_time=self.world.time,
        )

    def read_state(self) -> RobotState:
        """The state of the last control frame (no simulation step)."""
        self._require()
        if self._state is None:
            raise StaleStateError(f"{self}: no state yet")
        return self._state

    def wait_state(self, timeout: float | None = None) -> RobotState:
        """Advance one control period (and, with ``realtime``, wait for it) and return the new state."""
        self._require()
        if timeout is not None and timeout <= 0:
            raise StaleStateError(f"{self}: timeout {timeout} s expired before the next frame")
        self.plant.step(self.period)
        if self.realtime:
            due = self._last_wall + self.period
            now = time.monotonic()
            if due > now:
                time.sleep(due - now)
            self._last_wall = max(due, now - self.period)
        self._state = self._make_state()
        return self._state

    @property
    def last_setpoint(self) -> NDArray[np.float64]:
        """The last accepted joint setpoint (the measured position when none since connect/stop), rad."""
        return (self._last_cmd if self._last_cmd is not None else self.plant.joint_positions()).copy()

    @property
    def sim_time(self) -> float:
        """Simulated time, seconds."""
        return self.world.time

    # ---- commands -------------------------------------------------------------------------------------
    def servo_joints(self, q: NDArray[np.float64]) -> None:
        """Joint setpoint ``(dof,)`` rad for the end of the next control period.

        Raises RobotCommandError (nothing applied) for a wrong shape, NaN/inf, a target outside the limits,
        or a jump faster than ``max_step_factor`` × the joint speed limit.
        """
        self._require()
        target = self.check_joint_target(q)
        ref = self._last_cmd if self._last_cmd is not None else self.plant.joint_positions()
        allowed = self.plant.velocity_limits * self.period * self._max_step_factor + 1e-6
        jump = np.abs(target - ref)
        bad = np.nonzero(jump > allowed)[0]
        if bad.size:
            j = int(bad[0])
            raise RobotCommandError(
                f"{self}: joint {j} setpoint jumps {jump[j]:.4f} rad in one period "
                f"({self.period * 1e3:.1f} ms); "
                f"the speed limit allows {allowed[j]:.4f} rad"
            )
        try:
            self.plant.set_joint_position_target(target)
        except PlantCommandError as exc:
            raise RobotCommandError(str(exc)) from exc
        self._last_cmd = target

    def set_gripper(self, open_: bool, *, width: float | None = None, force: float | None = None) -> None:
        """Open or close (non-blocking); ``width`` m overrides the full stroke, ``force`` N the grip force."""
        self._require()
        g = self.plant.gripper
        target = (g.spec.max_width if open_ else 0.0) if width is None else width
        try:
            g.command(target, force=force)
        except PlantCommandError as exc:
            raise RobotCommandError(f"{self}: {exc}") from exc
        self._gripper_open = bool(open_)

    def stop(self) -> None:
        """Hold the current position (the servo target becomes the measured pose)."""
        self._require()
        self.plant.hold()
        self._last_cmd = None


def _world_with_table(world: SimWorld | None) -> tuple[SimWorld, bool]:
    """``(world, owned)``: the given world, or a new one with a table at z = 0 that the robot owns."""
    if world is not None:
        return world, False
    w = SimWorld(SimConfig())
    w.add_table()
    return w, True


class SimUR3(SimRobot):
    """The twin UR3 (CB3): 125 Hz control by default (500 Hz like an e-Series with ``control_rate_hz=500``).

    Args:
        world: an existing world to put the robot in (default: a new world with a table at z = 0).
        control_rate_hz: control rate.
        realtime: pace ``wait_state`` by the wall clock.
        q0: initial joint positions (default :data:`~metadp_deploy.sim.plant.UR3_HOME`).
    """

    def __init__(
        self,
        world: SimWorld | None = None,
        *,
        control_rate_hz: float = 125.0,
        realtime: bool = False,
        q0: NDArray[np.float64] | None = None,
    ) -> None:
        w, owns = _world_with_table(world)
        super().__init__(
            UR3Plant(w, q0=q0), control_rate_hz=control_rate_hz, realtime=realtime, owns_world=owns
        )


class SimPanda(SimRobot):
    """The twin Franka Panda: 250 Hz control by default (the real FCI runs at 1 kHz)."""

    def __init__(
        self,
        world: SimWorld | None = None,
        *,
        control_rate_hz: float = 250.0,
        realtime: bool = False,
        q0: NDArray[np.float64] | None = None,
    ) -> None:
        w, owns = _world_with_table(world)
        super().__init__(
            PandaPlant(w, q0=q0), control_rate_hz=control_rate_hz, realtime=realtime, owns_world=owns
        )


def make_sim_robot(name: str, world: SimWorld | None = None, *, realtime: bool = False) -> SimRobot:
    """``"sim-ur3"`` → :class:`SimUR3`, ``"sim-panda"`` → :class:`SimPanda` (ValueError otherwise)."""
    if name == "sim-ur3":
        return SimUR3(world, realtime=realtime)
    if name == "sim-panda":
        return SimPanda(world, realtime=realtime)
    raise ValueError(f"robot: unknown twin robot {name!r}; expected one of {list(SIM_ROBOT_NAMES)}")
