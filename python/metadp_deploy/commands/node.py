"""``metadp-deploy node ROLE``: run one runtime node on its own (camera, policy, controller or driver).

Multi-machine deployment: run a Zenoh router (``zenohd``, or ``metadp-deploy node router``) and start every
node as its client with ``--connect tcp/ROUTER:7447`` (``tls/…`` with ``--tls-ca``), each with its own
``--user``/``--password`` (the router's ACL then lets only the controller publish robot commands).
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from pathlib import Path
from typing import Any

from metadp_deploy.commands import options

HELP = "run one runtime node (camera | policy | controller | driver | router) and connect it over Zenoh"

logger = logging.getLogger(__name__)

ROLES = ("camera", "policy", "controller", "driver", "router")


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("role", choices=ROLES, help="which node to run")
    net = parser.add_argument_group("network")
    net.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="router/peer endpoint, e.g. tcp/10.0.0.2:7447 (repeatable); with it the node is a client",
    )
    net.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="listen endpoint (router, or a peer), e.g. tcp/0.0.0.0:7447",
    )
    net.add_argument("--namespace", default="metadp", help="key-expression prefix (default metadp)")
    net.add_argument("--tls-ca", type=Path, help="CA certificate (PEM) for tls/ endpoints")
    net.add_argument(
        "--tls-cert", type=Path, help="this node's certificate (router: its listening certificate)"
    )
    net.add_argument("--tls-key", type=Path, help="this node's private key")
    net.add_argument("--mtls", action="store_true", help="router: require client certificates")
    net.add_argument("--user", help="user name (user/password authentication)")
    net.add_argument("--password-file", type=Path, help="file holding the password (first line)")
    net.add_argument("--credentials", type=Path, help="router: user:password file")
    net.add_argument(
        "--acl",
        action="store_true",
        help="router: the allow-list ACL (each user, named by its role, publishes only its own keys; needs "
        "--credentials)",
    )
    net.add_argument(
        "--acl-file",
        type=Path,
        metavar="ACL.json",
        help="router: also write the generated Zenoh access_control table here (to read or audit)",
    )
    role = parser.add_argument_group("role options")
    role.add_argument(
        "--robot",
        choices=("ur3", "panda", "sim-ur3", "sim-panda"),
        help="driver: the robot; policy: whose packaged checkpoint to load without --checkpoint "
        "(default ur3)",
    )
    role.add_argument("--host", help="driver: robot controller IP")
    role.add_argument(
        "--camera",
        action="append",
        default=[],
        metavar="NAME=SERIAL",
        help="camera: a RealSense by serial number (repeatable)",
    )
    role.add_argument(
        "--calibration", type=Path, help="camera: hand-eye calibration file (T_world_cam per camera)"
    )
    role.add_argument("--fps", type=float, default=15.0, help="camera: frames per second (default 15)")
    role.add_argument(
        "--checkpoint", type=Path, help="policy: checkpoint folder (default: the one packaged for --robot)"
    )
    role.add_argument(
        "--device",
        default="auto",
        help="policy: torch device: auto (CUDA if available, else CPU; default), cpu, cuda:N",
    )
    role.add_argument("--instruction", help="controller: the language instruction")
    role.add_argument("--task", help="controller: task name (its meta-label schedule)")
    role.add_argument("--episodes", type=int, default=1, help="controller: episodes to run (default 1)")
    role.add_argument(
        "--max-keyposes", type=int, default=25, help="controller: keyposes per episode (default 25)"
    )


def session_config(args: argparse.Namespace) -> Any:
    """The :class:`~metadp_deploy.runtime.session.SessionConfig` from the network options."""
    from metadp_deploy.runtime.session import SessionConfig, TlsFiles, robot_command_acl

    password = None
    if args.password_file is not None:
        password = args.password_file.read_text(encoding="utf-8").splitlines()[0].strip()
    if (args.user is None) != (password is None):
        raise ValueError("--user and --password-file: give both or neither")
    tls = None
    if args.tls_ca is not None:
        tls = TlsFiles(
            root_ca=args.tls_ca, certificate=args.tls_cert, private_key=args.tls_key, mutual=args.mtls
        )
    if args.role == "router":
        if not args.listen:
            raise ValueError("--listen: a router needs an endpoint, e.g. tcp/0.0.0.0:7447")
        if args.acl and args.credentials is None:
            raise ValueError("--acl: the ACL names authenticated users; give --credentials users.txt too")
        if args.acl_file is not None and not args.acl:
            raise ValueError("--acl-file: writes the ACL of --acl; give --acl too")
        return SessionConfig.router(
            tuple(args.listen),
            tls=tls,
            credentials_file=args.credentials,
            access_control=robot_command_acl(args.namespace) if args.acl else None,
        )
    if args.connect and not args.listen:
        return SessionConfig.client(tuple(args.connect), tls=tls, user=args.user, password=password)
    if not args.listen and not args.connect:
        raise ValueError("give --connect tcp/ROUTER:7447 (client) or --listen/--connect endpoints (peer)")
    return SessionConfig(
        mode="peer",
        listen=tuple(args.listen),
        connect=tuple(args.connect),
        tls=tls,
        user=args.user,
        password=password,
    )


def _wait_for_signal() -> None:
    done = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    done.wait()


#: The role options, the roles that use them and their defaults: an option given to another role is refused.
ROLE_OPTIONS: dict[str, tuple[tuple[str, ...], Any]] = {
    "robot": (("driver", "policy"), None),
    "host": (("driver",), None),
    "camera": (("camera",), []),
    "calibration": (("camera",), None),
    "fps": (("camera",), 15.0),
    "checkpoint": (("policy",), None),
    "device": (("policy",), "auto"),
    "instruction": (("controller",), None),
    "task": (("controller",), None),
    "episodes": (("controller",), 1),
    "max_keyposes": (("controller",), 25),
}


def check_role_options(args: argparse.Namespace) -> None:
    """Refuse a role option given to a role that does not use it (it would be dropped otherwise)."""
    for name, (roles, default) in ROLE_OPTIONS.items():
        if args.role not in roles and getattr(args, name) != default:
            flag = "--" + name.replace("_", "-")
            raise ValueError(f"{flag}: an option of the {'/'.join(roles)} node, not of the {args.role} node")


def main(args: argparse.Namespace) -> int:
    from metadp_deploy.runtime.deployment import DeploymentConfig, NodeDevices, build_nodes

    check_role_options(args)
    cfg = session_config(args)
    if args.role == "router":
        from metadp_deploy.runtime.session import open_session

        if args.acl_file is not None and cfg.access_control is not None:
            import json

            from metadp_deploy.fileio import atomic_write_text

            atomic_write_text(
                args.acl_file, json.dumps({"access_control": cfg.access_control}, indent=2) + "\n"
            )
            logger.info("wrote the router's ACL to %s", args.acl_file)
        session = open_session(cfg)
        try:
            logger.info("router listening on %s", ", ".join(cfg.listen))
            _wait_for_signal()
            return 0
        finally:
            session.close()
    deployment = DeploymentConfig(
        roles=(args.role,),
        namespace=args.namespace,
        session=cfg,
        camera_rate=args.fps,
        camera_trigger=False,
    )
    devices = NodeDevices()
    robot: Any = None
    if args.role == "policy":
        from metadp_deploy.runtime.deployment import load_policy_predictor

        devices.predictor = load_policy_predictor(
            args.checkpoint, options.resolve_device(args.device), robot=args.robot or "ur3"
        )
    elif args.role == "camera":
        from metadp_deploy.runtime.hardware import camera_specs, realsense_cameras

        specs = camera_specs(args.camera, args.calibration)
        devices.sources = realsense_cameras(specs)
    elif args.role == "driver":
        from metadp_deploy.robots.factory import RobotConfig, connect_robot

        if args.robot is None:
            raise ValueError("--robot: the driver needs a robot (ur3 --host IP, panda --host IP)")
        robot = devices.robot = connect_robot(RobotConfig(args.robot, host=args.host, realtime=True))
    elif args.role == "controller":
        from metadp_deploy.runtime.episode import EpisodeConfig
        from metadp_deploy.runtime.hardware import ControllerRunConfig

        run_cfg = ControllerRunConfig(
            task=args.task or "",
            instruction=args.instruction or "",
            episodes=args.episodes,
            episode=EpisodeConfig(max_keyposes=args.max_keyposes),
        )
    try:
        nodes = build_nodes(deployment, devices)
    except BaseException:
        if robot is not None:
            robot.disconnect()
        raise
    try:
        if nodes.controller is not None:
            from metadp_deploy.runtime.hardware import run_controller

            results = run_controller(nodes.controller, run_cfg)
            for r in results:
                sys.stdout.write(f"episode {r.seed}: {r.steps} keyposes, error={r.error}\n")
            return 0
        logger.info("%s node running (Ctrl-C to stop)", args.role)
        _wait_for_signal()
        return 0
    finally:
        nodes.close()
        if robot is not None:
            robot.disconnect()
