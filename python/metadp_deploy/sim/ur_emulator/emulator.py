"""The UR3 controller emulator: the twin (or a kinematic arm) behind the UR wire protocols on loopback.

::

    with UREmulator(EmulatorConfig(ports=EmulatorPorts.free())) as emu:   # every port picked free
        emu.ports.realtime, emu.ports.dashboard, ...
        # connect a client (metadp_deploy.robots.ur.UR3) to 127.0.0.1 with these ports

What it serves (see :mod:`.servers`): realtime frames of exactly the advertised version's length at the
control
rate, primary/secondary version and robot-state messages (10 Hz) and text messages, URScript programs run by
:mod:`.urscript` against :mod:`.controller`, RTDE (:mod:`.rtde`), the dashboard and the Robotiq gripper
socket.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
from types import TracebackType
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from metadp_deploy.motion.ik import DHParameters
from metadp_deploy.robots.ur import constants as urc
from metadp_deploy.sim.ur_emulator import frames
from metadp_deploy.sim.ur_emulator.controller import Controller, ControllerStats
from metadp_deploy.sim.ur_emulator.plants import EmulatorPlant, make_plant
from metadp_deploy.sim.ur_emulator.rtde import RTDE_PORT, RtdeServer, RtdeStats
from metadp_deploy.sim.ur_emulator.servers import DashboardServer, RobotiqServer, StateServer, TcpServer

if TYPE_CHECKING:
    from metadp_deploy.robots.ur.ur3 import UR3Config

logger = logging.getLogger(__name__)

__all__ = ["SUPPORTED_VERSIONS", "EmulatorConfig", "EmulatorPorts", "UREmulator", "parse_version"]

#: Versions the emulator advertises: CB3 3.14 (125 Hz, 1116-byte frames) and e-Series 5.9 (500 Hz, 1140
# bytes);
#: other 3.x/5.x versions work too and get their own frame length.
SUPPORTED_VERSIONS = ("3.14", "5.9")


def parse_version(text: str) -> tuple[int, int]:
    """``"3.14"`` → ``(3, 14)``; raises ValueError for anything that is not a 3.x or 5.x version."""
    try:
        major_s, minor_s = text.strip().split(".")[:2]
        major, minor = int(major_s), int(minor_s)
    except ValueError:
        raise ValueError(f"version: expected MAJOR.MINOR such as 3.14 or 5.9, got {text!r}") from None
    if major not in (3, 5) or minor < 0:
        raise ValueError(f"version: expected a CB3 3.x or e-Series 5.x version, got {text!r}")
    return major, minor


@dataclasses.dataclass(frozen=True)
class EmulatorPorts:
    """Ports to bind (0: pick a free port). Defaults are the UR standard ports."""

    primary: int = urc.PRIMARY_PORT
    secondary: int = urc.SECONDARY_PORT
    realtime: int = urc.REALTIME_PORT
    dashboard: int = urc.DASHBOARD_PORT
    robotiq: int = urc.ROBOTIQ_PORT
    rtde: int = RTDE_PORT

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= 65535:
                raise ValueError(f"ports.{f.name}: expected 0..65535, got {v!r}")

    @classmethod
    def free(cls) -> EmulatorPorts:
        """Every port chosen by the OS (for tests that run side by side)."""
        return cls(0, 0, 0, 0, 0, 0)


@dataclasses.dataclass(frozen=True)
class EmulatorConfig:
    """Emulator settings.

    Attributes:
        host: address to bind (loopback by default).
        ports: ports to bind.
        version: advertised software version, ``"3.14"`` (CB3, 125 Hz) or ``"5.9"`` (e-Series, 500 Hz).
        plant: ``"twin"`` (PyBullet twin, default) or ``"kinematic"`` (fast, no physics).
        q0: initial joints ``(6,)`` rad for a new plant (default: the twin's home pose).
        powered: start powered with brakes released; False starts in POWER_OFF (dashboard power on + brake
        release).
        unlock_delay: seconds after a protective stop before it may be unlocked.
        allow_remote_sockets: let programs ``socket_open`` hosts other than loopback.
        realtime_priority: SCHED_FIFO priority of the control clock thread (None: normal scheduling).
        clock: ``"realtime"`` (a cycle every control period of wall-clock time, as a real controller) or
            ``"lockstep"`` (a cycle as soon as the streaming program has consumed the host's reply to the
            previous frame: a deterministic twin; see :mod:`.controller`).
        dh: the arm's DH table for a new plant (None: the nominal UR3). A perturbed table stands for a
            factory-calibrated arm: the plant moves with it and the primary interface publishes it in
            KinematicsInfo, as a real controller publishes its calibration.
    """

    host: str = "127.0.0.1"
    ports: EmulatorPorts = dataclasses.field(default_factory=EmulatorPorts)
    version: str = "3.14"
    plant: str = "twin"
    q0: tuple[float, ...] | None = None
    powered: bool = True
    unlock_delay: float = 5.0
    allow_remote_sockets: bool = False
    realtime_priority: int | None = None
    clock: str = "realtime"
    dh: DHParameters | None = None

    def __post_init__(self) -> None:
        parse_version(self.version)
        if self.clock not in ("realtime", "lockstep"):
            raise ValueError(f"clock: expected 'realtime' or 'lockstep', got {self.clock!r}")
        if self.plant not in ("twin", "kinematic"):
            raise ValueError(f"plant: expected 'twin' or 'kinematic', got {self.plant!r}")
        if self.q0 is not None and len(self.q0) != 6:
            raise ValueError(f"q0: expected 6 joint positions, got {len(self.q0)}")
        if self.realtime_priority is not None and not 1 <= self.realtime_priority <= 99:
            raise ValueError(f"realtime_priority: expected 1..99 or None, got {self.realtime_priority}")
        if not self.unlock_delay >= 0:
            raise ValueError(f"unlock_delay: expected >= 0 s, got {self.unlock_delay}")
        if self.dh is not None and not isinstance(self.dh, DHParameters):
            raise ValueError(f"dh: expected DHParameters or None, got {type(self.dh).__name__}")


class UREmulator:
    """Controller + servers. Start with :meth:`start` (or a ``with`` block); :meth:`close` stops everything.

    Args:
        config: settings.
        plant: a plant to drive instead of creating one from ``config.plant`` (e.g. a
            :class:`~.plants.TwinPlant` around a task scene's arm). The emulator closes only plants it
            created.
    """

    def __init__(self, config: EmulatorConfig | None = None, *, plant: EmulatorPlant | None = None) -> None:
        self.config = config or EmulatorConfig()
        self.version = parse_version(self.config.version)
        q0 = None if self.config.q0 is None else np.asarray(self.config.q0, dtype=np.float64)
        self._owns_plant = plant is None
        if plant is not None and self.config.dh is not None and plant.dh != self.config.dh:
            raise ValueError("UREmulator: config.dh differs from the DH table of the given plant")
        self.plant: EmulatorPlant = (
            plant if plant is not None else make_plant(self.config.plant, q0, dh=self.config.dh)
        )
        allowed = (
            None
            if self.config.allow_remote_sockets
            else frozenset({"127.0.0.1", "localhost", self.config.host})
        )
        self.controller = Controller(
            self.plant,
            version=self.version,
            unlock_delay=self.config.unlock_delay,
            powered=self.config.powered,
            allowed_hosts=allowed,
            realtime_priority=self.config.realtime_priority,
            lockstep=self.config.clock == "lockstep",
        )
        self._servers: dict[str, TcpServer] = {}
        self._started = False
        self._lock = threading.Lock()

    # ---- lifecycle ----------------------------------------------------------------------------------------
    def start(self) -> UREmulator:
        """Bind every port and start the control clock. Raises OSError naming a port that is taken."""
        with self._lock:
            if self._started:
                raise RuntimeError("emulator already started")
            host, ports = self.config.host, self.config.ports
            vmsg = frames.build_version_message(self.version, bugfix=0, build=0)
            # major.minor.bugfix.build, the numbers RTDE's "get URControl version" reports
            polyscope = f"{self.version[0]}.{self.version[1]}.0.0"
            try:
                self._servers["realtime"] = StateServer(
                    "realtime", host, ports.realtime, self.controller, vmsg
                )
                self._servers["primary"] = StateServer("primary", host, ports.primary, self.controller, vmsg)
                self._servers["secondary"] = StateServer(
                    "secondary", host, ports.secondary, self.controller, vmsg
                )
                self._servers["dashboard"] = DashboardServer(
                    host, ports.dashboard, self.controller, polyscope
                )
                self._servers["robotiq"] = RobotiqServer(host, ports.robotiq, self.controller)
                self._servers["rtde"] = RtdeServer(host, ports.rtde, self.controller, self.controller.io)
            except OSError:
                for s in self._servers.values():
                    s.close()
                self._servers.clear()
                raise
            ctl = self.controller
            ctl.frame_listeners.append(self.send_realtime_frame)
            rtde = self._servers["rtde"]
            if isinstance(rtde, RtdeServer):
                ctl.frame_listeners.append(lambda _frame: rtde.publish(ctl.last_sample()))
            ctl.state_listeners.append(self._servers["primary"].broadcast)
            ctl.state_listeners.append(self._servers["secondary"].broadcast)
            ctl.text_listeners.append(self._servers["primary"].broadcast)
            for s in self._servers.values():
                s.start()
            ctl.start()
            self._started = True
        logger.info(
            "ur emulator: UR3 %s (%s plant) on %s: realtime %d, primary %d, secondary %d, dashboard %d, "
            "robotiq %d, rtde %d",
            self.config.version,
            type(self.plant).__name__,
            host,
            *self.bound_ports_tuple(),
        )
        return self

    def close(self) -> None:
        """Stop the program, the clock and the servers; close the plant if the emulator made it."""
        with self._lock:
            self.controller.close()
            for s in self._servers.values():
                s.close()
            self._servers.clear()
            self._started = False
            if self._owns_plant:
                self.plant.close()

    def __enter__(self) -> UREmulator:
        return self.start() if not self._started else self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    # ---- info ---------------------------------------------------------------------------------------------
    @property
    def ports(self) -> EmulatorPorts:
        """The ports actually bound (differs from the config where it asked for 0)."""
        if not self._servers:
            raise RuntimeError("emulator not started")
        s = self._servers
        return EmulatorPorts(
            primary=s["primary"].port,
            secondary=s["secondary"].port,
            realtime=s["realtime"].port,
            dashboard=s["dashboard"].port,
            robotiq=s["robotiq"].port,
            rtde=s["rtde"].port,
        )

    def client_config(self, **overrides: Any) -> UR3Config:
        """The client settings (:class:`~metadp_deploy.robots.ur.ur3.UR3Config`) that reach this emulator on
        ``127.0.0.1``: every bound port filled in; ``overrides`` set any other field."""
        from metadp_deploy.robots.ur.ur3 import UR3Config

        p = self.ports
        return UR3Config(
            host="127.0.0.1",
            realtime_port=p.realtime,
            primary_port=p.primary,
            secondary_port=p.secondary,
            dashboard_port=p.dashboard,
            gripper_port=p.robotiq,
            **overrides,
        )

    def bound_ports_tuple(self) -> tuple[int, int, int, int, int, int]:
        p = self.ports
        return (p.realtime, p.primary, p.secondary, p.dashboard, p.robotiq, p.rtde)

    @property
    def period(self) -> float:
        """Control period, seconds."""
        return self.controller.period

    def send_realtime_frame(self, frame: bytes) -> None:
        """Push one realtime frame to every realtime client, its ``test_value`` stamped with the send time
        (:func:`frames.stamp_send_time`); the controller calls it once per cycle (a frame listener)."""
        self._servers["realtime"].broadcast(frames.stamp_send_time(frame))

    def stats(self) -> ControllerStats:
        """The control clock's counters (cycles, missed servo cycles, protective stops, ...)."""
        return self.controller.stats()

    def rtde_stats(self) -> RtdeStats:
        """The RTDE server's counters (clients, packages sent/skipped, bad packages)."""
        server = self._servers.get("rtde")
        if not isinstance(server, RtdeServer):
            raise RuntimeError("emulator not started")
        return server.stats()

    def joint_positions(self) -> NDArray[np.float64]:
        """``(6,)`` the plant's measured joints, rad."""
        return self.controller.joint_positions()

    # ---- faults and operator actions (tests, capture) ----------------------------------------------------
    def drop_connections(self) -> None:
        """Close every client connection and the running program's sockets, as a network failure would.

        The servers keep listening, so a client can reconnect. The program loses its reverse socket and stops
        through its own read-timeout path.
        """
        for s in self._servers.values():
            s.drop_clients()
        prog = self.controller._program
        if prog is not None:
            prog[0].close_sockets()

    def guide(self, q: NDArray[np.float64]) -> None:
        """Push the arm toward ``q`` by hand while freedrive is on (see :meth:`Controller.guide`)."""
        self.controller.guide(q)

    def trigger_protective_stop(self, reason: str = "external") -> None:
        """Raise a protective stop (as a collision would)."""
        self.controller.trigger_protective_stop(reason)
