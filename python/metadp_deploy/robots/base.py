"""The common robot interface that the UR3 driver, the Panda driver and the twin implement.

Conventions (everywhere in the project):

- Joint positions in radians, velocities in rad/s, ordered base → wrist.
- Poses are ``(7,)`` float64 arrays ``[x, y, z, qx, qy, qz, qw]``: position in metres and a unit
  quaternion **xyzw**, of the tool centre point (TCP) in the robot's base frame.
- Times are ``time.monotonic()`` seconds on the host unless a field says otherwise.

The servo stream is clocked by the robot: a control loop calls :meth:`Robot.wait_state` (which returns
when the next state frame arrives, once per control period) and then :meth:`Robot.servo_joints` with the
setpoint for the next period. A driver never acts on an invalid command: :meth:`servo_joints` raises
:class:`RobotCommandError` for a wrong shape, a non-finite value or a target outside the joint limits,
and sends nothing.
"""

from __future__ import annotations

import abc
import dataclasses
import logging
from types import TracebackType
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from metadp_deploy.motion.ik import DHParameters

logger = logging.getLogger(__name__)


class DeviceNotConnectedError(ConnectionError):
    """The device is not connected (call ``connect()`` first, or the link was lost)."""


class DeviceAlreadyConnectedError(ConnectionError):
    """``connect()`` was called on a device that is already connected."""


class StaleStateError(ConnectionError):
    """No state frame arrived within the allowed time: the link or the controller stalled."""


class RobotCommandError(ValueError):
    """A command was refused before anything was sent (wrong shape, NaN, outside limits, ...)."""


class RobotFaultError(RuntimeError):
    """The robot reports a fault (protective stop, emergency stop, program stopped, ...)."""


@dataclasses.dataclass(frozen=True)
class GripperState:
    """The gripper as last reported.

    Attributes:
        width: opening between the fingers, metres.
        is_open: True when the last command was "open" (the policy's openness flag).
        object_detected: True when the fingers stopped on an object (Robotiq OBJ 1/2).
        stale: the driver could not read the gripper lately: ``width`` and ``object_detected`` are the last
            values read, not the current ones (the driver retries and reconnects).
    """

    width: float
    is_open: bool
    object_detected: bool = False
    stale: bool = False


@dataclasses.dataclass(frozen=True)
class RobotState:
    """One state frame.

    Attributes:
        timestamp: host ``time.monotonic()`` when the frame was received, seconds.
        q: ``(dof,)`` joint positions, rad.
        qd: ``(dof,)`` joint velocities, rad/s.
        tcp_pose: ``(7,)`` TCP pose in the base frame, ``[x, y, z, qx, qy, qz, qw]``
            (metres, unit quaternion xyzw).
        gripper: the gripper state.
        controller_time: the controller's own clock, seconds (``nan`` if it has none).
        protective_stop: the controller holds the arm in a protective/safeguard stop.
        emergency_stop: an emergency stop is active.
        program_running: a motion program (for the UR: the control script) is running.
        speed_scaling: the controller's speed scaling in [0, 1] (1.0 if not applicable).
    """

    timestamp: float
    q: NDArray[np.float64]
    qd: NDArray[np.float64]
    tcp_pose: NDArray[np.float64]
    gripper: GripperState
    controller_time: float = float("nan")
    protective_stop: bool = False
    emergency_stop: bool = False
    program_running: bool = True
    speed_scaling: float = 1.0

    @property
    def is_fault(self) -> bool:
        """True when the arm cannot move (protective or emergency stop)."""
        return self.protective_stop or self.emergency_stop


class Robot(abc.ABC):
    """An arm with a parallel gripper, commanded by joint setpoints at its control rate.

    Subclasses set ``name``, ``dof``, ``control_rate_hz`` and the joint limits, and implement the
    abstract methods. Usable as a context manager (connects on enter, stops and disconnects on exit).
    """

    #: Human-readable model name, e.g. ``"ur3"`` or ``"panda"``.
    name: str = "robot"
    #: Number of arm joints.
    dof: int = 6
    #: Rate at which the robot delivers state frames and accepts setpoints, Hz.
    control_rate_hz: float = 125.0

    # ---- limits (readable while disconnected) ---------------------------------------------------------
    @property
    @abc.abstractmethod
    def joint_limits(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(lower, upper)`` joint position limits, each ``(dof,)`` rad."""

    @property
    @abc.abstractmethod
    def joint_velocity_limits(self) -> NDArray[np.float64]:
        """``(dof,)`` maximum joint speed, rad/s."""

    @property
    def calibrated_dh(self) -> DHParameters | None:
        """The arm's own DH table as the robot reports it (a UR controller's factory calibration, read at
        :meth:`connect`), or None: the model's nominal kinematics apply (the default)."""
        return None

    # ---- lifecycle ------------------------------------------------------------------------------------
    @abc.abstractmethod
    def connect(self) -> None:
        """Open the link. Raises :class:`DeviceAlreadyConnectedError` if already connected."""

    @abc.abstractmethod
    def disconnect(self) -> None:
        """Stop streaming and close the link. Safe to call twice."""

    @property
    @abc.abstractmethod
    def is_connected(self) -> bool:
        """Whether the link is up."""

    # ---- state ----------------------------------------------------------------------------------------
    @abc.abstractmethod
    def read_state(self) -> RobotState:
        """The latest state frame, without waiting. Raises :class:`StaleStateError` if it is too old."""

    @abc.abstractmethod
    def wait_state(self, timeout: float | None = None) -> RobotState:
        """Block until the next state frame (the control clock) and return it.

        Args:
            timeout: seconds; default a few control periods. Raises :class:`StaleStateError` on expiry.
        """

    # ---- commands -------------------------------------------------------------------------------------
    @abc.abstractmethod
    def servo_joints(self, q: NDArray[np.float64]) -> None:
        """Send one joint setpoint ``(dof,)`` rad, to be reached one control period from now.

        Raises :class:`RobotCommandError` (nothing sent) for an invalid target.
        """

    @abc.abstractmethod
    def set_gripper(self, open_: bool, *, width: float | None = None, force: float | None = None) -> None:
        """Open or close the gripper (non-blocking).

        Args:
            open_: True to open, False to close.
            width: target opening in metres instead of fully open/closed.
            force: grip force limit, newtons (driver default if None).
        """

    @abc.abstractmethod
    def stop(self) -> None:
        """Stop the arm now (decelerate to rest and hold) and stop any running motion program."""

    def recover(self, *, unlock: bool = False) -> None:
        """Make the arm commandable again after a stop or a fault. Only ever called explicitly (the runtime's
        ``DriverCore.recover``, an operator command); a driver never re-arms by itself.

        Args:
            unlock: also clear a protective stop where the robot allows it (for the UR: the dashboard's
                ``unlock protective stop`` after the controller's wait; an operator decision, or the twin's
                ``--auto-unlock``).

        The default (robots without a control program to restart) only checks the state: it raises
        :class:`RobotFaultError` while a protective or emergency stop is active.
        """
        st = self.read_state()
        if st.is_fault:
            raise RobotFaultError(
                f"{self}: the arm is in a {'protective' if st.protective_stop else 'emergency'} stop; "
                "clear it on the robot first"
            )

    # ---- helpers --------------------------------------------------------------------------------------
    def check_joint_target(self, q: NDArray[np.float64]) -> NDArray[np.float64]:
        """Validate a joint target; return it as a ``(dof,)`` float64 array or raise RobotCommandError."""
        arr = np.asarray(q, dtype=np.float64)
        if arr.shape != (self.dof,):
            raise RobotCommandError(f"{self}: joint target must have shape ({self.dof},), got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise RobotCommandError(f"{self}: joint target contains NaN or inf: {arr.tolist()}")
        lo, hi = self.joint_limits
        bad = np.nonzero((arr < lo) | (arr > hi))[0]
        if bad.size:
            j = int(bad[0])
            raise RobotCommandError(
                f"{self}: joint {j} target {arr[j]:.4f} rad is outside its limits [{lo[j]:.4f}, {hi[j]:.4f}]"
            )
        return arr

    def __enter__(self) -> Robot:
        self.connect()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        try:
            if self.is_connected:
                self.stop()
        except Exception:  # the link may already be gone; disconnect anyway
            logger.exception("%s: stop on exit failed", self)
        finally:
            self.disconnect()

    def __str__(self) -> str:
        return f"{type(self).__name__}({self.name})"
