"""The deployment file: every setting of a run in one TOML (``metadp-deploy run --config deploy.toml``).

Tables (each a typed dataclass loaded with :func:`metadp_deploy.config.load_toml`; an unknown key or a bad
value is an error that names the field, e.g. ``safety.workspace_lo: expected 3 items, got 2``):

- ``[robot]`` :class:`RobotSection`: kind, host, controller version, servo rate, real-time priority, read
  timeout, speed scaling; ``[robot.gripper]`` :class:`GripperSection`.
- ``[safety]`` :class:`SafetySection`: workspace box, joint limits, watchdog, stale-frame limit, tracking
  limit; ``[safety.cartesian]`` the Cartesian limits (:class:`~metadp_deploy.motion.CartesianLimits`).
- ``[[cameras]]`` :class:`CameraSection`: name, serial, resolution, rate, calibration file.
- ``[policy]`` :class:`PolicySection`: checkpoint, device, steps, whether a twin-trained checkpoint may drive
  a real arm.
- ``[zenoh]`` :class:`ZenohSection`: mode, endpoints, TLS, credentials, ACL (multi-machine set-ups; a
  single-process run keeps its sessions private and refuses this table).
- ``[run]`` :class:`RunSection`: task, instruction, episodes, seed, keyposes per episode.

Commented examples: ``configs/twin-ur3.toml``, ``configs/real-ur3-d435i.toml``, ``configs/real-panda.toml``.
Command-line flags override the file (:func:`apply_overrides`).
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any, Literal

from metadp_deploy.config import ConfigError, from_dict, load_toml
from metadp_deploy.motion.linear import CartesianLimits
from metadp_deploy.robots.factory import REAL_ROBOTS, ROBOT_KINDS, RobotConfig
from metadp_deploy.runtime.driver import DriverConfig
from metadp_deploy.runtime.messages import MAX_SAMPLES
from metadp_deploy.runtime.safety import SafetyConfig

__all__ = [
    "CameraSection",
    "DeploymentFile",
    "GripperSection",
    "PolicySection",
    "RobotSection",
    "RunSection",
    "SafetySection",
    "TwinCheckpointError",
    "ZenohSection",
    "check_checkpoint_origin",
    "checkpoint_data_source",
    "load_deployment",
]

#: UR controller generations and their servo rates (Hz).
UR_VERSIONS = {"cb3": 125.0, "e-series": 500.0}


class TwinCheckpointError(ValueError):
    """A real-robot run was given a checkpoint trained on the twin (or of unknown origin)."""


def _positive(where: str, value: float) -> None:
    if not math.isfinite(value) or value <= 0:
        raise ValueError(f"{where}: expected a positive number, got {value}")


@dataclasses.dataclass(frozen=True)
class GripperSection:
    """``[robot.gripper]``.

    Attributes:
        enabled: connect the gripper (Robotiq 2F-85 on the UR3, Franka Hand on the Panda).
        speed: closing speed as a fraction of the gripper's maximum, (0, 1].
        force: grasp force as a fraction of the gripper's maximum, (0, 1].
    """

    enabled: bool = True
    speed: float = 1.0
    force: float = 0.6

    def __post_init__(self) -> None:
        for name in ("speed", "force"):
            v = getattr(self, name)
            if not 0 < v <= 1:
                raise ValueError(f"robot.gripper.{name}: expected a fraction in (0, 1], got {v}")


@dataclasses.dataclass(frozen=True)
class RobotSection:
    """``[robot]``.

    Attributes:
        kind: ``"ur3"``, ``"panda"`` (real arms), ``"sim-ur3"`` or ``"sim-panda"`` (the twin).
        host: the controller's address (real arms).
        version: UR3 only: ``"cb3"`` (125 Hz), ``"e-series"`` (500 Hz) or ``"auto"``; the controller's
            reported version is checked against it at connect.
        servo_rate_hz: the setpoint rate (0: the robot's own). UR3: must be the version's rate (the
            controller clocks the loop); Panda: franky's control rate, 1..1000.
        realtime_priority: SCHED_FIFO priority of the servo thread (UR3; None: normal scheduling).
        servo_stream: UR3 only: ``"python"`` or ``"native"`` (the Rust servo stream that never takes the GIL,
            ``UR3Config.servo_stream``); ``sim-ur3``: the UR client's behind the emulator, ``"native"`` with
            ``run --realtime`` only.
        read_timeout_ms: UR3: the control program stops the arm after this long without a setpoint, 1..200.
        speed_scaling: scales the Cartesian limits of every motion (and the Panda's dynamics factor), (0, 1].
        gripper: the gripper.
    """

    kind: str = "sim-ur3"
    host: str | None = None
    version: Literal["auto", "cb3", "e-series"] = "auto"
    servo_rate_hz: float = 0.0
    realtime_priority: int | None = None
    servo_stream: str = "python"
    read_timeout_ms: int = 50
    speed_scaling: float = 1.0
    gripper: GripperSection = dataclasses.field(default_factory=GripperSection)

    def __post_init__(self) -> None:
        if self.kind not in ROBOT_KINDS:
            raise ValueError(f"robot.kind: expected one of {list(ROBOT_KINDS)}, got {self.kind!r}")
        if self.kind in REAL_ROBOTS and not (self.host and self.host.strip()):
            raise ValueError(f"robot.host: the {self.kind} needs its controller's address")
        if self.kind not in REAL_ROBOTS and self.host is not None:
            raise ValueError(f"robot.host: the twin ({self.kind}) has no controller address")
        if self.version != "auto" and self.kind not in ("ur3", "sim-ur3"):
            raise ValueError(f"robot.version: a UR3 setting, the robot is {self.kind}")
        if self.servo_rate_hz != 0.0:
            if self.kind == "ur3" and self.servo_rate_hz not in UR_VERSIONS.values():
                raise ValueError(
                    f"robot.servo_rate_hz: a UR3 is clocked by its controller at 125 (CB3) or 500 Hz "
                    f"(e-series), got {self.servo_rate_hz}"
                )
            if (
                self.kind == "ur3"
                and self.version != "auto"
                and UR_VERSIONS[self.version] != self.servo_rate_hz
            ):
                raise ValueError(
                    f"robot.servo_rate_hz: {self.servo_rate_hz} Hz does not match robot.version "
                    f"{self.version!r} ({UR_VERSIONS[self.version]:g} Hz)"
                )
            if self.kind == "panda" and not 1.0 <= self.servo_rate_hz <= 1000.0:
                raise ValueError(f"robot.servo_rate_hz: expected 1..1000 Hz, got {self.servo_rate_hz}")
            if self.kind not in REAL_ROBOTS:
                raise ValueError(f"robot.servo_rate_hz: real robots only, the robot is {self.kind}")
        if self.realtime_priority is not None:
            if self.kind != "ur3":
                raise ValueError(f"robot.realtime_priority: a UR3 setting, the robot is {self.kind}")
            if not 1 <= self.realtime_priority <= 99:
                raise ValueError(f"robot.realtime_priority: expected 1..99, got {self.realtime_priority}")
        if self.servo_stream not in ("python", "native"):
            raise ValueError(f"robot.servo_stream: expected 'python' or 'native', got {self.servo_stream!r}")
        if self.servo_stream != "python" and self.kind not in ("ur3", "sim-ur3"):
            raise ValueError(f"robot.servo_stream: a UR3 setting, the robot is {self.kind}")
        if not 1 <= self.read_timeout_ms <= 200:
            raise ValueError(f"robot.read_timeout_ms: expected 1..200 ms, got {self.read_timeout_ms}")
        if not 0 < self.speed_scaling <= 1:
            raise ValueError(f"robot.speed_scaling: expected (0, 1], got {self.speed_scaling}")

    def robot_config(self) -> RobotConfig:
        """The robot factory's config for this section (real robots get their driver settings)."""
        if self.kind == "ur3":
            ur3: dict[str, Any] = {
                "read_timeout_ms": self.read_timeout_ms,
                "realtime_priority": self.realtime_priority,
                "servo_stream": self.servo_stream,
                "gripper": self.gripper.enabled,
                "gripper_speed": round(255 * self.gripper.speed),
                "gripper_force": round(255 * self.gripper.force),
            }
            return RobotConfig("ur3", host=self.host, ur3=ur3)
        if self.kind == "panda":
            panda: dict[str, Any] = {
                "gripper": self.gripper.enabled,
                "gripper_speed": 0.1 * self.gripper.speed,  # the Franka Hand: 0.1 m/s, 70 N at most
                "gripper_force": 70.0 * self.gripper.force,
                "relative_dynamics_factor": 0.3 * self.speed_scaling,
            }
            if self.servo_rate_hz:
                panda["control_rate_hz"] = self.servo_rate_hz
            return RobotConfig("panda", host=self.host, panda=panda)
        return RobotConfig(self.kind)

    def check_connected(self, robot: Any) -> None:
        """Refuse a connected UR3 whose controller version or rate differs from the configured one."""
        if self.kind != "ur3":
            return
        rate = float(getattr(robot, "control_rate_hz", 0.0))
        if self.version != "auto" and rate != UR_VERSIONS[self.version]:
            raise ValueError(
                f"robot.version: configured {self.version!r} ({UR_VERSIONS[self.version]:g} Hz), the "
                f"controller at {self.host} runs at {rate:g} Hz (version {getattr(robot, 'version', None)})"
            )
        if self.servo_rate_hz and rate != self.servo_rate_hz:
            raise ValueError(
                f"robot.servo_rate_hz: configured {self.servo_rate_hz:g} Hz, the controller at {self.host} "
                f"runs at {rate:g} Hz"
            )


@dataclasses.dataclass(frozen=True)
class SafetySection:
    """``[safety]`` (see :class:`~metadp_deploy.runtime.safety.SafetyConfig` for the checks).

    Attributes:
        workspace_lo, workspace_hi: the TCP box in the base frame, m (set the lower z above the table).
        joint_velocity_fraction: the joint path may use this fraction of the joint speed limits, (0, 1].
        max_joint_acceleration: rad/s².
        max_target_age: targets older than this are refused, s.
        watchdog_timeout: hold when a watched heartbeat is older than this, s.
        watched_roles: roles whose heartbeats the driver needs while moving.
        stale_frame_limit: the driver faults (``link_lost``) after this long without a robot state frame, s.
        tracking_limit: hold when the measured TCP is farther than this from the commanded one, m.
        max_motion_duration: refuse motions planned longer than this, s.
        estop_roles: roles whose e-stops the driver obeys.
        cartesian: linear/angular velocity, acceleration and jerk limits of the straight lines.
    """

    workspace_lo: tuple[float, float, float] = (-0.7, -0.7, 0.0)
    workspace_hi: tuple[float, float, float] = (0.7, 0.7, 0.8)
    joint_velocity_fraction: float = 0.8
    max_joint_acceleration: float = 15.0
    max_target_age: float = 0.5
    watchdog_timeout: float = 0.5
    watched_roles: tuple[str, ...] = ("controller", "policy")
    stale_frame_limit: float = 1.0
    tracking_limit: float = 0.05
    max_motion_duration: float = 20.0
    estop_roles: tuple[str, ...] = ("controller", "operator")
    cartesian: CartesianLimits = dataclasses.field(default_factory=CartesianLimits)

    def __post_init__(self) -> None:
        for name in ("stale_frame_limit", "tracking_limit"):
            try:
                _positive(f"safety.{name}", getattr(self, name))
            except TypeError as exc:
                raise ValueError(f"safety.{name}: {exc}") from exc
        try:
            self.safety_config(1.0)
        except ValueError as exc:
            raise ValueError(f"safety.{exc}") from exc

    def safety_config(self, speed_scaling: float) -> SafetyConfig:
        """The driver's safety checks, the Cartesian limits scaled by ``speed_scaling``."""
        return SafetyConfig(
            workspace_lo=self.workspace_lo,
            workspace_hi=self.workspace_hi,
            limits=self.cartesian.scaled(speed_scaling) if speed_scaling != 1.0 else self.cartesian,
            joint_velocity_fraction=self.joint_velocity_fraction,
            max_joint_acceleration=self.max_joint_acceleration,
            max_target_age=self.max_target_age,
            watchdog_timeout=self.watchdog_timeout,
            watched_roles=self.watched_roles,
            max_motion_duration=self.max_motion_duration,
        )

    def driver_config(self, speed_scaling: float, **kw: Any) -> DriverConfig:
        """The driver's settings (``kw``: further :class:`DriverConfig` fields)."""
        return DriverConfig(
            safety=self.safety_config(speed_scaling),
            stale_limit=self.stale_frame_limit,
            tracking_limit=self.tracking_limit,
            **kw,
        )


@dataclasses.dataclass(frozen=True)
class CameraSection:
    """``[[cameras]]`` (real robots; the twin renders its own rig).

    Attributes:
        name: the camera's name (as the checkpoint and the calibration file call it).
        serial: the RealSense serial number.
        width, height: stream resolution, px (a mode the D4xx supports, e.g. 640×480, 848×480, 1280×720).
        fps: stream rate (6, 15, 30, 60 or 90).
        calibration: the hand-eye calibration file of this camera.
    """

    name: str
    serial: str
    calibration: Path
    width: int = 640
    height: int = 480
    fps: int = 15

    def __post_init__(self) -> None:
        if not self.name.isidentifier():
            raise ValueError(f"cameras.name: expected an identifier like 'front', got {self.name!r}")
        if not self.serial.strip():
            raise ValueError(f"cameras.serial: camera {self.name!r} needs its serial number")
        if (self.width, self.height) not in (
            (424, 240),
            (480, 270),
            (640, 360),
            (640, 480),
            (848, 480),
            (1280, 720),
        ):
            raise ValueError(
                f"cameras.width/height: {self.width}x{self.height} is not a D4xx colour+depth mode "
                "(640x480, 848x480, 1280x720, 640x360, 480x270, 424x240)"
            )
        if self.fps not in (6, 15, 30, 60, 90):
            raise ValueError(f"cameras.fps: expected 6, 15, 30, 60 or 90, got {self.fps}")


@dataclasses.dataclass(frozen=True)
class PolicySection:
    """``[policy]``.

    Attributes:
        kind: ``"metadp"`` (the checkpoint) or ``"expert"`` (the twin's scripted expert; twin only).
        checkpoint: checkpoint folder (None: the packaged default, trained on the twin).
        device: torch device (``auto``: CUDA if present).
        steps: denoising steps (0: the checkpoint's default).
        samples: keyposes sampled per step, of which the policy returns the consensus (0: the policy's
            default, ``runtime.predictor.DEFAULT_SAMPLES``; 1: a single sample), 0..``MAX_SAMPLES``.
        accept_twin_checkpoint: let a checkpoint trained on the twin (or of unknown origin) drive a real arm.
    """

    kind: Literal["metadp", "expert"] = "metadp"
    checkpoint: Path | None = None
    device: str = "auto"
    steps: int = 0
    samples: int = 0
    accept_twin_checkpoint: bool = False

    def __post_init__(self) -> None:
        if not 0 <= self.steps <= 1000:
            raise ValueError(f"policy.steps: expected 0..1000, got {self.steps}")
        if not 0 <= self.samples <= MAX_SAMPLES:
            raise ValueError(f"policy.samples: expected 0..{MAX_SAMPLES}, got {self.samples}")
        if not self.device:
            raise ValueError("policy.device: expected auto, cpu or cuda[:N]")


@dataclasses.dataclass(frozen=True)
class TlsSection:
    """``[zenoh.tls]``: PEM files."""

    root_ca: Path
    certificate: Path | None = None
    private_key: Path | None = None
    mutual: bool = False

    def __post_init__(self) -> None:
        if (self.certificate is None) != (self.private_key is None):
            raise ValueError("zenoh.tls.certificate/private_key: give both or neither")


@dataclasses.dataclass(frozen=True)
class ZenohSection:
    """``[zenoh]``: the session of a node started on its own (``node ROLE --config``).

    Attributes:
        mode: ``"client"`` (of a router) or ``"peer"``.
        connect: endpoints to connect to, e.g. ``["tls/10.0.0.2:7447"]``.
        listen: endpoints to listen on.
        namespace: key-expression prefix.
        tls: TLS files.
        user: user name (user/password authentication).
        password_file: file whose first line is the password.
        acl: the router enforces the allow-list ACL (needs credentials).
    """

    mode: Literal["client", "peer"] = "client"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    namespace: str = "metadp"
    tls: TlsSection | None = None
    user: str | None = None
    password_file: Path | None = None
    acl: bool = False

    def __post_init__(self) -> None:
        if (self.user is None) != (self.password_file is None):
            raise ValueError("zenoh.user/password_file: give both or neither")
        if self.acl and self.user is None:
            raise ValueError("zenoh.acl: an ACL needs authenticated users (set zenoh.user/password_file)")
        if self.mode == "client" and not self.connect:
            raise ValueError("zenoh.connect: a client needs a router endpoint, e.g. ['tls/10.0.0.2:7447']")
        for ep in (*self.connect, *self.listen):
            proto, _, rest = ep.partition("/")
            if proto not in ("tcp", "tls", "quic", "unixsock-stream") or not rest:
                raise ValueError(f"zenoh.connect/listen: expected PROTO/HOST:PORT, got {ep!r}")


@dataclasses.dataclass(frozen=True)
class RunSection:
    """``[run]``.

    Attributes:
        task: task name (the twin's task; on a real arm its meta-label schedule).
        instruction: the language instruction (None: the twin task's first).
        episodes: episodes to run.
        seed: first seed.
        max_keyposes: keyposes per episode at most, 1..25.
    """

    task: str | None = None
    instruction: str | None = None
    episodes: int = 1
    seed: int = 1000
    max_keyposes: int = 25

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ValueError(f"run.episodes: expected >= 1, got {self.episodes}")
        if not 1 <= self.max_keyposes <= 25:
            raise ValueError(f"run.max_keyposes: expected 1..25, got {self.max_keyposes}")


@dataclasses.dataclass(frozen=True)
class DeploymentFile:
    """A whole deployment file (see the module docstring)."""

    robot: RobotSection = dataclasses.field(default_factory=RobotSection)
    safety: SafetySection | None = None
    cameras: tuple[CameraSection, ...] = ()
    policy: PolicySection = dataclasses.field(default_factory=PolicySection)
    zenoh: ZenohSection | None = None
    run: RunSection = dataclasses.field(default_factory=RunSection)

    def __post_init__(self) -> None:
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise ValueError(f"cameras.name: each camera needs its own name, got {names}")
        real = self.robot.kind in REAL_ROBOTS
        if real and not self.cameras:
            raise ValueError(f"cameras: a real {self.robot.kind} run needs at least one [[cameras]] table")
        if not real and self.cameras:
            raise ValueError(
                f"cameras: the twin ({self.robot.kind}) renders its own cameras; remove [[cameras]]"
            )
        if real and self.policy.kind == "expert":
            raise ValueError("policy.kind: the scripted expert needs the twin's scene state (twin only)")
        if real and self.run.task is None:
            raise ValueError(
                f"run.task: a real {self.robot.kind} run needs the task (its meta-label schedule)"
            )
        if real and self.run.instruction is None:
            raise ValueError(f"run.instruction: a real {self.robot.kind} run needs the instruction")

    def driver_config(self, **kw: Any) -> DriverConfig | None:
        """The driver's settings from ``[safety]`` and ``robot.speed_scaling`` (None: neither is set)."""
        if self.safety is None and self.robot.speed_scaling == 1.0:
            return None
        section = self.safety or SafetySection()
        return section.driver_config(self.robot.speed_scaling, **kw)


def load_deployment(path: str | Path) -> DeploymentFile:
    """Read and validate a deployment file.

    Raises:
        FileNotFoundError: no such file.
        ConfigError: the file does not parse or a field is wrong; the message names the file and field.
    """
    return load_toml(DeploymentFile, path)


def deployment_from_dict(data: dict[str, Any]) -> DeploymentFile:
    """:func:`load_deployment` from already-parsed data (tests, overrides)."""
    return from_dict(DeploymentFile, data)


def checkpoint_data_source(checkpoint: Path) -> str:
    """Where a checkpoint's training data came from: ``config.json``'s ``data_source`` (``"twin"``,
    ``"real"``, ``"synthetic"``), ``"twin"`` for the packaged default and ``"unknown"`` when not recorded."""
    from metadp_deploy.policy.checkpoint import resolve_checkpoint
    from metadp_deploy.runtime.deployment import packaged_checkpoints

    folder = resolve_checkpoint(checkpoint)
    if folder.resolve() in {p.resolve() for p in packaged_checkpoints()}:
        return "twin"
    try:
        cfg = json.loads((folder / "config.json").read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{folder / 'config.json'}: cannot read the checkpoint's config: {exc}") from exc
    source = cfg.get("data_source", "unknown")
    return source if isinstance(source, str) else "unknown"


def check_checkpoint_origin(checkpoint: Path | None, *, accept_twin: bool, robot: str = "ur3") -> None:
    """On a real arm: refuse a checkpoint trained on the twin (or whose origin is not recorded) unless
    ``accept_twin`` (``policy.accept_twin_checkpoint`` in the deployment file).

    Raises:
        TwinCheckpointError: naming the checkpoint, its recorded origin and the setting that allows it.
    """
    from metadp_deploy.runtime.deployment import default_checkpoint

    path = checkpoint if checkpoint is not None else default_checkpoint(robot)
    source = checkpoint_data_source(path)
    if source == "real" or accept_twin:
        return
    what = "the packaged default checkpoint" if checkpoint is None else f"checkpoint {path}"
    raise TwinCheckpointError(
        f"policy.checkpoint: {what} was trained on {source} data (config.json data_source={source!r}), not "
        "on this robot; give a checkpoint trained on real demonstrations (train --data-source real), or set "
        "policy.accept_twin_checkpoint = true in the deployment file to run it anyway"
    )
