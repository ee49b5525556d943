"""UR controller constants: ports, modes, UR3 model data (see the project's UR reference notes).

Everything here is plain data shared by the client and the emulator. Sources for each value are the UR
client-interface guides, the UR Client Library (URCL) and the UR ROS description packages.
"""

from __future__ import annotations

import enum
import math

import numpy as np
from numpy.typing import NDArray

# ---- ports ------------------------------------------------------------------------------------------------
PRIMARY_PORT = 30001
SECONDARY_PORT = 30002
REALTIME_PORT = 30003
DASHBOARD_PORT = 29999
ROBOTIQ_PORT = 63352
#: Host-side port that the control program connects back to (URCL's reverse-interface default).
REVERSE_PORT = 50001

#: Scale of the fixed-point values in a reverse-interface message (URCL MULT_jointstate).
REVERSE_MULT = 1_000_000


class RobotMode(enum.IntEnum):
    """Robot modes (URCL ``ur/datatypes.h``)."""

    NO_CONTROLLER = -1
    DISCONNECTED = 0
    CONFIRM_SAFETY = 1
    BOOTING = 2
    POWER_OFF = 3
    POWER_ON = 4
    IDLE = 5
    BACKDRIVE = 6
    RUNNING = 7
    UPDATING_FIRMWARE = 8


class SafetyMode(enum.IntEnum):
    """Safety modes (URCL ``ur/datatypes.h``)."""

    NORMAL = 1
    REDUCED = 2
    PROTECTIVE_STOP = 3
    RECOVERY = 4
    SAFEGUARD_STOP = 5
    SYSTEM_EMERGENCY_STOP = 6
    ROBOT_EMERGENCY_STOP = 7
    VIOLATION = 8
    FAULT = 9
    VALIDATE_JOINT_ID = 10
    UNDEFINED_SAFETY_MODE = 11
    AUTOMATIC_MODE_SAFEGUARD_STOP = 12
    SYSTEM_THREE_POSITION_ENABLING_STOP = 13
    THREE_POSITION_ENABLING_STOP = 14
    IMMI_EMERGENCY_STOP = 15


#: Safety modes in which the arm cannot move because of a protective/safeguard stop.
PROTECTIVE_SAFETY_MODES = frozenset(
    {
        SafetyMode.PROTECTIVE_STOP,
        SafetyMode.SAFEGUARD_STOP,
        SafetyMode.AUTOMATIC_MODE_SAFEGUARD_STOP,
        SafetyMode.SYSTEM_THREE_POSITION_ENABLING_STOP,
        SafetyMode.THREE_POSITION_ENABLING_STOP,
    }
)
#: Safety modes that are an emergency stop or a fault.
EMERGENCY_SAFETY_MODES = frozenset(
    {
        SafetyMode.SYSTEM_EMERGENCY_STOP,
        SafetyMode.ROBOT_EMERGENCY_STOP,
        SafetyMode.IMMI_EMERGENCY_STOP,
        SafetyMode.VIOLATION,
        SafetyMode.FAULT,
    }
)


class ProgramState(enum.IntEnum):
    """Value of the realtime ``program_state`` slot.

    The realtime guide does not spell the encoding out; we use the RTDE ``runtime_state`` numbering
    (documented choice). The parser only relies on ``PLAYING`` meaning "a program runs".
    """

    STOPPING = 0
    STOPPED = 1
    PLAYING = 2
    PAUSING = 3
    PAUSED = 4
    RESUMING = 5


class ControlMode(enum.IntEnum):
    """Control mode in word 7 of a reverse-interface message (URCL ``comm/control_mode.h``)."""

    STOPPED = -2
    UNINITIALIZED = -1
    IDLE = 0
    SERVOJ = 1
    SPEEDJ = 2
    FORWARD = 3
    SPEEDL = 4
    POSE = 5
    FREEDRIVE = 6
    TOOL_IN_CONTACT = 7
    TORQUE = 8


class FreedriveAction(enum.IntEnum):
    """Word 1 of a FREEDRIVE reverse-interface message."""

    STOP = -1
    NOOP = 0
    START = 1


# ---- servoj parameter ranges (UR Script Manual, URCL ur_driver.h) ------------------------------------------
SERVOJ_LOOKAHEAD_RANGE = (0.03, 0.2)
SERVOJ_GAIN_RANGE = (100.0, 2000.0)
#: Clamp of the reverse-interface read timeout for realtime modes, ms (URCL robot_receive_timeout.cpp).
MAX_RT_RECEIVE_TIMEOUT_MS = 200

# ---- UR3 (CB3) model ---------------------------------------------------------------------------------------
#: The UR3's DH table (nominal, and the calibrated one a controller reports) is a
#: :class:`metadp_deploy.motion.ik.DHParameters`; its kinematics and IK are in :mod:`metadp_deploy.motion.ik`.

#: Joint position limits, rad. The controller allows ±2π on every joint; the elbow is kept to ±π as in the
#: UR ROS description (self-collision), which is what the project uses everywhere.
UR3_JOINT_LOWER: NDArray[np.float64] = np.array([-2 * math.pi, -2 * math.pi, -math.pi] + [-2 * math.pi] * 3)
UR3_JOINT_UPPER: NDArray[np.float64] = -UR3_JOINT_LOWER
#: Joint speed limits, rad/s (π for base/shoulder/elbow, 2π for the wrists).
UR3_VELOCITY_LIMITS: NDArray[np.float64] = np.array([math.pi] * 3 + [2 * math.pi] * 3)

#: Control periods by controller generation, seconds.
CB3_PERIOD = 0.008
E_SERIES_PERIOD = 0.002
