"""Robot drivers behind one interface (:class:`metadp_deploy.robots.base.Robot`).

Backends are imported from their own modules (``metadp_deploy.robots.ur``, ...), never from here, so that
importing this package pulls in no SDK.
"""

from metadp_deploy.robots.base import (
    DeviceAlreadyConnectedError,
    DeviceNotConnectedError,
    GripperState,
    Robot,
    RobotCommandError,
    RobotFaultError,
    RobotState,
    StaleStateError,
)

__all__ = [
    "DeviceAlreadyConnectedError",
    "DeviceNotConnectedError",
    "GripperState",
    "Robot",
    "RobotCommandError",
    "RobotFaultError",
    "RobotState",
    "StaleStateError",
]
