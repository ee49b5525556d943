"""The one place that wires the runtime's nodes: :func:`build_nodes` (a :class:`DeploymentConfig` and the
devices in, the started nodes out).

The twin run (:mod:`~metadp_deploy.runtime.embedded`), the real-robot run
(:mod:`~metadp_deploy.runtime.hardware`), ``metadp-deploy node ROLE`` and the benchmarks all build their
driver core and nodes here, so a node is created the same way whichever path asks for it::

    nodes = build_nodes(
        DeploymentConfig(driver=DriverConfig()),
        NodeDevices(robot=robot, sources=sources, predictor=predictor),
    )
    try:
        ...  # nodes.controller, nodes.core
    finally:
        nodes.close()

The devices (robot, camera sources, predictor) are made by the caller: a twin, a RealSense rig or a
checkpoint. A device given for a role this process does not run, or a role without its device, is an error
(nothing is silently dropped).
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import secrets
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from metadp_deploy.cameras.base import Camera
from metadp_deploy.motion import ArmKinematics, PandaKinematics, URKinematics
from metadp_deploy.robots.base import Robot
from metadp_deploy.runtime import acl
from metadp_deploy.runtime.driver import DriverConfig, DriverCore
from metadp_deploy.runtime.messages import Keys, RoleKeys
from metadp_deploy.runtime.nodes import (
    CameraNode,
    ControllerNode,
    DriverNode,
    Node,
    PolicyNode,
    Predictor,
)
from metadp_deploy.runtime.session import SessionConfig, free_port, open_session

logger = logging.getLogger(__name__)

__all__ = [
    "PACKAGED_CHECKPOINTS",
    "ROLES",
    "DeployedNodes",
    "DeploymentConfig",
    "NodeDevices",
    "build_driver_core",
    "build_nodes",
    "check_steps",
    "default_checkpoint",
    "kinematics_for_robot",
    "load_policy_predictor",
    "packaged_checkpoints",
]

#: The node roles, in start order (the driver listens first; the others link to the nodes before them).
ROLES = ("driver", "camera", "policy", "controller")


@dataclasses.dataclass(frozen=True)
class DeploymentConfig:
    """Which nodes this process runs and how they are set up.

    Attributes:
        roles: the roles to start (a subset of :data:`ROLES`; ``node ROLE`` runs one).
        namespace: key-expression prefix of the deployment.
        session: the Zenoh session of this process's nodes (a client of a router, a peer). None: a private
            loopback mesh, one session per node on free ``127.0.0.1`` ports, scouting off (all nodes in one
            process: the twin and the single-host real run).
        driver: the driver's settings (safety limits, watchdog, stale-frame limit).
        camera_rate: frames per second of each camera.
        camera_trigger: the camera also captures at once on the policy's trigger.
        estop_senders: roles whose e-stops the driver obeys (None: any sender that can reach the key).
        heartbeat_period: seconds between heartbeats.
        auth: the roles' message keys (every message signed by its sender's role key and checked by its
            receivers). None: fresh per-run keys on a private mesh (``session`` None); unsigned otherwise
            (several machines: identity from the router's authenticated users and its ACL).
    """

    roles: tuple[str, ...] = ROLES
    namespace: str = "metadp"
    session: SessionConfig | None = None
    driver: DriverConfig = dataclasses.field(default_factory=DriverConfig)
    camera_rate: float = 10.0
    camera_trigger: bool = True
    estop_senders: tuple[str, ...] | None = tuple(sorted(acl.senders("e-stop engage/release")))
    heartbeat_period: float = 0.1
    auth: RoleKeys | None = None

    def __post_init__(self) -> None:
        unknown = [r for r in self.roles if r not in ROLES]
        if unknown or not self.roles or len(set(self.roles)) != len(self.roles):
            raise ValueError(f"roles: expected distinct roles of {list(ROLES)}, got {list(self.roles)}")
        if not self.namespace or any(c in self.namespace for c in "*$?#") or self.namespace.endswith("/"):
            raise ValueError(f"namespace: expected a plain key prefix like 'metadp', got {self.namespace!r}")
        if not 0.0 < self.camera_rate <= 120.0:
            raise ValueError(f"camera_rate: expected (0, 120] frames per second, got {self.camera_rate}")
        if not 0.0 < self.heartbeat_period <= 1.0:
            raise ValueError(f"heartbeat_period: expected (0, 1] s, got {self.heartbeat_period}")


@dataclasses.dataclass
class NodeDevices:
    """What the nodes drive, made by the caller.

    Attributes:
        robot: the connected robot (driver role).
        robot_lock: lock the driver holds around robot calls (a lock-step twin shared with its cameras).
        sources: camera sources (camera role).
        predictor: the model adapter (policy role).
    """

    robot: Robot | None = None
    robot_lock: Any = None
    sources: Sequence[Camera] = ()
    predictor: Predictor | None = None


@dataclasses.dataclass
class DeployedNodes:
    """The nodes :func:`build_nodes` started (None for a role this process does not run)."""

    keys: Keys
    core: DriverCore | None = None
    driver: DriverNode | None = None
    camera: CameraNode | None = None
    policy: PolicyNode | None = None
    controller: ControllerNode | None = None
    shared_session: Any = None

    def nodes(self) -> list[Node]:
        """The started nodes, in start order."""
        return [n for n in (self.driver, self.camera, self.policy, self.controller) if n is not None]

    def close(self) -> None:
        """Close the nodes in reverse start order (the driver last: it stops the servo loop)."""
        for node in reversed(self.nodes()):
            with contextlib.suppress(Exception):
                node.close()
        if self.shared_session is not None:
            with contextlib.suppress(Exception):
                self.shared_session.close()
            self.shared_session = None


def kinematics_for_robot(robot: Robot, *, max_joint_step: float = 0.5) -> ArmKinematics:
    """Kinematics of a connected robot (the one place that builds them for a robot).

    Its model's solver on the robot's own DH table where it reports one (:attr:`Robot.calibrated_dh`: a UR
    controller's factory calibration), the nominal table otherwise; the robot's joint limits; the tool
    transform fitted to the reported TCP pose. ``max_joint_step`` (rad) is the largest joint change one
    solve may make.
    """
    state = robot.read_state()
    kin: ArmKinematics
    if robot.name in ("ur3", "ur3e"):
        lo, hi = robot.joint_limits
        dh = robot.calibrated_dh
        kin = URKinematics(robot.name, dh=dh, lower=lo, upper=hi, max_joint_step=max_joint_step)
        logger.info("%s: kinematics on the %s DH table", robot, "nominal" if dh is None else "calibrated")
    elif robot.name == "panda":
        lo, hi = robot.joint_limits
        kin = PandaKinematics(lower=lo, upper=hi, max_joint_step=max_joint_step)
    else:
        raise ValueError(f"robot: no kinematics for model {robot.name!r} (expected ur3, ur3e or panda)")
    return kin.with_tcp_from_state(state.q, state.tcp_pose)


def build_driver_core(robot: Robot, config: DriverConfig, *, robot_lock: Any = None) -> DriverCore:
    """The driver core of a connected robot (its kinematics fitted at connect); not started."""
    return DriverCore(robot, kinematics_for_robot(robot), config, robot_lock=robot_lock)


#: The checkpoint packaged for each arm's default twin task: its folder under ``metadp_deploy/assets``
#: (``ur3``: peg-insertion, ``scripts/default_checkpoint``; ``panda``: square-peg,
#: ``scripts/panda_checkpoint``).
PACKAGED_CHECKPOINTS: dict[str, str] = {"ur3": "default_checkpoint", "panda": "panda_checkpoint"}


def _assets() -> Path:
    return Path(__file__).resolve().parent.parent / "assets"


def packaged_checkpoints() -> list[Path]:
    """The packaged checkpoints installed in this copy of the package (of :data:`PACKAGED_CHECKPOINTS`)."""
    return [_assets() / name for name in PACKAGED_CHECKPOINTS.values() if (_assets() / name).is_dir()]


def default_checkpoint(robot: str = "ur3") -> Path:
    """The checkpoint packaged for ``robot``'s default task (``ur3``/``sim-ur3``: peg-insertion,
    ``panda``/``sim-panda``: square-peg; see :data:`PACKAGED_CHECKPOINTS`).

    While no Panda checkpoint is installed, a Panda gets the UR3's, with a warning that it only exercises the
    pipeline.

    Raises:
        ValueError: ``robot`` is not one of the four names.
        FileNotFoundError: the checkpoint is not installed (naming ``--checkpoint`` and ``--policy expert``).
    """
    arm = robot.removeprefix("sim-")
    if arm not in PACKAGED_CHECKPOINTS:
        raise ValueError(f"robot: expected ur3, sim-ur3, panda or sim-panda, got {robot!r}")
    path = _assets() / PACKAGED_CHECKPOINTS[arm]
    if arm == "panda" and not path.is_dir():
        logger.warning(
            "no Panda checkpoint is packaged; the UR3's (trained for sim-ur3 peg-insertion) only exercises "
            "the pipeline on %s (train one with scripts/panda_checkpoint/recipe.sh and pass --checkpoint)",
            robot,
        )
        path = _assets() / PACKAGED_CHECKPOINTS["ur3"]
    if not path.is_dir():
        raise FileNotFoundError(
            f"the default checkpoint is not installed at {path}; pass --checkpoint (or use --policy expert)"
        )
    return path


def check_steps(steps: int, num_steps: int) -> None:
    """Refuse a denoising step count the checkpoint cannot run (``0``: its default; else ``1..num_steps``).

    Raises:
        ValueError: naming ``--denoise-steps`` and the allowed range.
    """
    if isinstance(steps, bool) or not isinstance(steps, int) or not 0 <= steps <= num_steps:
        raise ValueError(
            f"--denoise-steps: expected 0 (the checkpoint's default) or 1..{num_steps} (the checkpoint's "
            f"diffusion steps), got {steps!r}"
        )


def load_policy_predictor(
    checkpoint: Path | None, device: str, steps: int = 0, *, robot: str = "ur3"
) -> Predictor:
    """The MetaDP predictor of ``checkpoint`` (None: the one packaged for ``robot``, see
    :func:`default_checkpoint`), with ``steps`` checked."""
    from metadp_deploy.policy.api import MetaDPPolicy
    from metadp_deploy.runtime.predictor import MetaDPPredictor

    policy = MetaDPPolicy.from_checkpoint(checkpoint or default_checkpoint(robot), device=device)
    check_steps(steps, int(policy.cfg.diffusion.num_steps))
    return MetaDPPredictor(policy)


def private_mesh(n: int, user: str, password: str, credentials: Path) -> list[SessionConfig]:
    """``n`` peer configs on free ``127.0.0.1`` ports, scouting off, each link authenticated with
    ``user``/``password`` (checked against the ``credentials`` file): a process without the per-run password
    cannot join the mesh, even when it finds its ports."""
    ports = tuple(free_port() for _ in range(n))
    return [
        dataclasses.replace(
            SessionConfig.mesh(ports[i], ports[:i]),
            user=user,
            password=password,
            credentials_file=credentials,
        )
        for i in range(n)
    ]


def _sessions(config: DeploymentConfig) -> list[Any]:
    """One open session per role: a private loopback mesh (per-run user/password), or the configured
    session shared by all."""
    if config.session is not None:
        return [open_session(config.session)]
    user, password = "metadp-run", secrets.token_urlsafe(24)
    opened: list[Any] = []
    with tempfile.TemporaryDirectory(prefix="metadp-run-") as tmp:  # 0700; Zenoh reads it at open
        credentials = Path(tmp) / "credentials.txt"
        fd = os.open(credentials, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(f"{user}:{password}\n")
        try:
            for cfg in private_mesh(len(config.roles), user, password, credentials):
                opened.append(open_session(cfg))
        except BaseException:
            for s in opened:
                s.close()
            raise
    return opened


def build_nodes(
    config: DeploymentConfig,
    devices: NodeDevices,
    *,
    on_core: Callable[[DriverCore], None] | None = None,
) -> DeployedNodes:
    """Start the nodes of ``config.roles`` over ``devices`` (the driver's servo loop runs when this returns).

    ``on_core`` is called with the driver core before its node (and servo loop) starts, e.g. to tie the
    lock-step twin's clock to it.

    Raises:
        ValueError: a role without its device, or a device for a role that is not run (named).
    """
    needs = {"driver": devices.robot is not None, "camera": bool(devices.sources)}
    needs["policy"] = devices.predictor is not None
    for role, given in needs.items():
        if role in config.roles and not given:
            what = {"driver": "a robot", "camera": "camera sources", "policy": "a predictor"}[role]
            raise ValueError(f"roles: the {role} node needs {what}")
        if given and role not in config.roles:
            raise ValueError(f"roles: a device for the {role} node was given, but {role} is not run here")
    keys = Keys(config.namespace)
    sessions = _sessions(config)
    shared = config.session is not None
    out = DeployedNodes(keys=keys, shared_session=sessions[0] if shared else None)
    auth = config.auth
    if auth is None and config.session is None:
        auth = RoleKeys.generate(acl.ROLES)  # per run; the keys never leave this process
    kw: dict[str, Any] = {"keys": keys, "heartbeat_period": config.heartbeat_period, "auth": auth}
    if shared:
        kw["owns_session"] = False
    try:
        for i, role in enumerate(config.roles):
            session = sessions[0 if shared else i]
            if role == "driver":
                if devices.robot is None:
                    raise ValueError("roles: the driver node needs a robot")
                out.core = build_driver_core(devices.robot, config.driver, robot_lock=devices.robot_lock)
                if on_core is not None:
                    on_core(out.core)
                estop = None if config.estop_senders is None else set(config.estop_senders)
                out.driver = DriverNode(session, out.core, estop_senders=estop, **kw)
            elif role == "camera":
                out.camera = CameraNode(
                    session, devices.sources, config.camera_rate, trigger=config.camera_trigger, **kw
                )
            elif role == "policy":
                if devices.predictor is None:
                    raise ValueError("roles: the policy node needs a predictor")
                out.policy = PolicyNode(session, devices.predictor, **kw)
            else:
                out.controller = ControllerNode(session, **kw)
    except BaseException:
        started = len(out.nodes())
        out.close()
        for s in [] if shared else sessions[started:]:
            with contextlib.suppress(Exception):
                s.close()
        raise
    return out
