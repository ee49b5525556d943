"""UR3 over plain TCP (no RTDE library): realtime state, the control program, dashboard, Robotiq gripper.

See :mod:`.ur3` for the robot class and the package README for the protocol notes.
"""

from metadp_deploy.robots.ur.dashboard import DashboardClient, DashboardError
from metadp_deploy.robots.ur.primary import PrimaryClient
from metadp_deploy.robots.ur.realtime import FrameError, FrameSplitter, RealtimeState, parse_realtime_frame
from metadp_deploy.robots.ur.robotiq import RobotiqError, RobotiqGripper
from metadp_deploy.robots.ur.servo_stream import ServoLog, ServoStream
from metadp_deploy.robots.ur.ur3 import UR3, UR3Config

__all__ = [
    "UR3",
    "DashboardClient",
    "DashboardError",
    "FrameError",
    "FrameSplitter",
    "PrimaryClient",
    "RealtimeState",
    "RobotiqError",
    "RobotiqGripper",
    "ServoLog",
    "ServoStream",
    "UR3Config",
    "parse_realtime_frame",
]
