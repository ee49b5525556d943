"""The UR3 controller emulator: the twin behind the UR wire protocols (realtime, primary/secondary, dashboard,
Robotiq gripper socket) with a URScript interpreter. See :mod:`.emulator` and the package README."""

from metadp_deploy.sim.ur_emulator.emulator import EmulatorConfig, EmulatorPorts, UREmulator, parse_version
from metadp_deploy.sim.ur_emulator.plants import EmulatorPlant, KinematicPlant, TwinPlant

__all__ = [
    "EmulatorConfig",
    "EmulatorPlant",
    "EmulatorPorts",
    "KinematicPlant",
    "TwinPlant",
    "UREmulator",
    "parse_version",
]
