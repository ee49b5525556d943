"""Real hardware for the runtime: the RealSense cameras of a run, the controller's loop, the hardware run.

The RealSense path needs ``pyrealsense2`` (the ``realsense`` extra; tests use the stand-in in
``tests/stand_ins``), the Panda path ``franky-control`` (the ``franka`` extra). The code paths are the ones
the twin uses: :class:`~metadp_deploy.runtime.driver.DriverCore` over the common robot interface, and
:class:`~metadp_deploy.runtime.nodes.CameraNode` over a :class:`~metadp_deploy.cameras.base.Camera`, wired by
:func:`metadp_deploy.runtime.deployment.build_nodes`.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from metadp_deploy.cameras.base import Camera
from metadp_deploy.robots.factory import REAL_ROBOTS, RobotConfig, connect_robot
from metadp_deploy.runtime.deployment import DeploymentConfig, NodeDevices, build_nodes, load_policy_predictor
from metadp_deploy.runtime.episode import EpisodeConfig, EpisodeResult, EpisodeRunner

logger = logging.getLogger(__name__)

__all__ = [
    "CameraSpec",
    "ControllerRunConfig",
    "HardwareRunConfig",
    "camera_specs",
    "realsense_cameras",
    "run_controller",
    "run_hardware",
]


@dataclasses.dataclass(frozen=True)
class CameraSpec:
    """One RealSense of a real run: name, serial, calibration file, stream mode.

    ``width``/``height`` None stream at the calibration's resolution (its ``K`` holds for that size only);
    a given size must equal it.
    """

    name: str
    serial: str
    calibration: Path
    width: int | None = None
    height: int | None = None
    fps: int = 15


def camera_specs(specs: list[str], calibration: Path | None) -> tuple[CameraSpec, ...]:
    """Camera specs from ``--camera NAME=SERIAL`` and ``--calibration`` (a file, or a folder of
    ``NAME.yaml``)."""
    if not specs:
        raise ValueError("--camera: give at least one NAME=SERIAL")
    if calibration is None:
        raise ValueError("--calibration: the camera node needs the hand-eye calibration (T_base_cam)")
    out = []
    for spec in specs:
        name, sep, serial = spec.partition("=")
        if not sep or not name or not serial:
            raise ValueError(f"--camera: expected NAME=SERIAL, got {spec!r}")
        path = calibration / f"{name}.yaml" if calibration.is_dir() else calibration
        out.append(CameraSpec(name, serial, path))
    return tuple(out)


def realsense_cameras(cameras: Sequence[CameraSpec]) -> list[Camera]:
    """Connected RealSense cameras for ``cameras``, each posed by its hand-eye calibration (eye-to-hand),
    streaming at the calibration's resolution with the calibrated ``K`` (a spec's other size is refused)."""
    from metadp_deploy.calibration.result import load_calibration
    from metadp_deploy.cameras.realsense import RealSenseCamera

    out: list[Camera] = []
    try:
        for cam in cameras:
            cal = load_calibration(cam.calibration, expected_camera=cam.name)
            if cal.mode != "eye-to-hand":
                raise ValueError(
                    f"{cam.calibration}: camera {cam.name!r} is {cal.mode}; the camera node supports "
                    "eye-to-hand only"
                )
            rs_cam = RealSenseCamera(
                cam.name, serial=cam.serial, calibration=cal, width=cam.width, height=cam.height, fps=cam.fps
            )
            rs_cam.connect()
            out.append(rs_cam)
    except BaseException:
        for c in out:
            c.close()
        raise
    return out


@dataclasses.dataclass(frozen=True)
class ControllerRunConfig:
    """The controller's episode loop on a real arm (no success oracle).

    Attributes:
        task: task name (its meta-label schedule).
        instruction: the language instruction.
        episodes: episodes to run.
        seed: seed of the first episode (the policy's noise).
        episode: episode settings (``max_keyposes``, ``steps``).
        on_estop: after an episode ended by the e-stop: ``"wait"`` (the operator recovers the arm) or
            ``"end"`` the run.
        recovery: follow the task's phase-aware recovery rules (``meta_labels.toml``) after each arrival.
        approach: follow the task's approach rules (``meta_labels.toml``): a stage's keypose keeps parts of
            the TCP pose the robot measures where the previous stage arrived.
    """

    task: str
    instruction: str
    episodes: int = 1
    seed: int = 0
    episode: EpisodeConfig = dataclasses.field(default_factory=EpisodeConfig)
    on_estop: str = "wait"
    recovery: bool = False
    approach: bool = False

    def __post_init__(self) -> None:
        if not self.task or not self.instruction:
            raise ValueError(
                "--task and --instruction: a real-robot run needs the task's schedule and the instruction"
            )
        if self.episodes < 1:
            raise ValueError(f"--episodes: expected >= 1, got {self.episodes}")
        if not 1 <= self.episode.max_keyposes <= 25:
            raise ValueError(f"--max-keyposes: expected 1..25, got {self.episode.max_keyposes}")
        if self.episode.steps < 0:
            raise ValueError(f"--steps: expected >= 0, got {self.episode.steps}")
        if self.on_estop not in ("wait", "end"):
            raise ValueError(f"--on-estop: expected 'wait' or 'end', got {self.on_estop!r}")


@dataclasses.dataclass(frozen=True)
class HardwareRunConfig:
    """``metadp-deploy run --robot ur3|panda``: every node in one process, a real arm.

    Attributes:
        robot: the robot and its driver settings.
        cameras: the RealSense cameras.
        checkpoint: MetaDP checkpoint folder (None: the one packaged for the robot).
        device: torch device of the policy.
        controller: the episode loop.
        deployment: the nodes' settings (driver safety, camera rate).
        accept_twin_checkpoint: let a checkpoint trained on the twin (or of unknown origin) drive the arm.
        check_robot: called with the connected robot before any node starts (e.g. the deployment file's
            controller version check); raises to refuse it.
    """

    robot: RobotConfig
    cameras: tuple[CameraSpec, ...]
    controller: ControllerRunConfig
    checkpoint: Path | None = None
    device: str = "cpu"
    deployment: DeploymentConfig = dataclasses.field(
        default_factory=lambda: DeploymentConfig(camera_rate=15.0, camera_trigger=False)
    )
    accept_twin_checkpoint: bool = False
    check_robot: Callable[[Any], None] | None = None

    def __post_init__(self) -> None:
        if self.robot.kind not in REAL_ROBOTS:
            raise ValueError(
                f"--robot: a hardware run needs one of {list(REAL_ROBOTS)}, got {self.robot.kind!r}"
            )
        if not self.cameras:
            raise ValueError("--camera: give at least one NAME=SERIAL")


def run_controller(
    controller: Any,
    cfg: ControllerRunConfig,
    *,
    core: Any = None,
    on_episode: Callable[[EpisodeResult], None] | None = None,
) -> list[EpisodeResult]:
    """The controller's episode loop on a real arm (no success oracle): the operator sets up each scene.

    ``core`` (the driver core, when it runs in this process) lets the operator recover a hold or fault before
    each episode.
    """
    from metadp_deploy.data.labels import load_meta_labels

    schedule = load_meta_labels().schedule(cfg.task)
    runner = EpisodeRunner(
        controller,
        schedule.label_at,
        cfg.instruction,
        config=cfg.episode,
        recovery=schedule if cfg.recovery else None,
        approach=schedule if cfg.approach else None,
    )
    results: list[EpisodeResult] = []
    try:
        for i in range(cfg.episodes):
            if core is not None:
                if core.estop.engaged and cfg.on_estop == "end":
                    logger.error("e-stop engaged (%s): the run ends (--on-estop end)", core.estop.reason)
                    break
                _operator_recovery(core)
            input(f"episode {i}: set up the scene, then press Enter (Ctrl-C stops the arm) ")
            res = runner.run(cfg.seed + i)
            results.append(res)
            if on_episode is not None:
                on_episode(res)
    except KeyboardInterrupt:
        controller.estop(True, "operator interrupt")
        raise
    return results


def run_hardware(
    cfg: HardwareRunConfig,
    *,
    recorder: Any = None,
    on_episode: Callable[[EpisodeResult], None] | None = None,
) -> list[EpisodeResult]:
    """``metadp-deploy run --robot ur3|panda``: every node in one process (private loopback Zenoh), real arm.

    There is no success oracle: each episode runs to ``max_keyposes`` or until the operator stops it (Ctrl-C;
    an e-stop is published on the way out). ``recorder`` (a rerun recorder) is attached to the controller's
    session.
    """
    from metadp_deploy.data.labels import load_meta_labels
    from metadp_deploy.runtime.deployment_file import check_checkpoint_origin

    load_meta_labels().schedule(cfg.controller.task)  # an unknown task fails before anything connects
    check_checkpoint_origin(cfg.checkpoint, accept_twin=cfg.accept_twin_checkpoint, robot=cfg.robot.kind)
    predictor = load_policy_predictor(
        cfg.checkpoint, cfg.device, cfg.controller.episode.steps, robot=cfg.robot.kind
    )
    sources = realsense_cameras(cfg.cameras)
    try:
        robot = connect_robot(cfg.robot)
    except BaseException:
        for cam in sources:
            cam.close()
        raise
    nodes = None
    try:
        if cfg.check_robot is not None:
            cfg.check_robot(robot)
        nodes = build_nodes(cfg.deployment, NodeDevices(robot=robot, sources=sources, predictor=predictor))
        if nodes.controller is None:
            raise ValueError("roles: a hardware run needs the controller in this process")
        if recorder is not None:
            recorder.attach(nodes.controller.session, nodes.keys, auth=nodes.controller.auth)
        return run_controller(nodes.controller, cfg.controller, core=nodes.core, on_episode=on_episode)
    finally:
        if nodes is not None:
            nodes.close()
        for cam in sources:
            cam.close()
        robot.disconnect()


def _operator_recovery(core: Any) -> None:
    """On a real arm a hold or fault is never recovered by itself: show the state and its cause and ask the
    operator, who inspects the arm and answers ``recover`` (or ``unlock`` to also unlock a protective stop
    through the dashboard, the operator's decision). Loops until the arm is ``IDLE``."""
    from metadp_deploy.runtime.arm_state import ArmState
    from metadp_deploy.runtime.driver import ArmNotReady

    while core.arm.state is not ArmState.IDLE:
        st = core.arm.status
        latch = f"; the e-stop latch is engaged ({core.estop.reason})" if core.estop.engaged else ""
        answer = input(
            f"the arm is {st.label}: {st.cause}{latch}. Inspect it, then type 'recover' "
            "(also releases the software e-stop; 'unlock' also unlocks a protective stop): "
        ).strip()
        if answer not in ("recover", "unlock"):
            continue
        if core.estop.engaged:
            core.release_estop()
        try:
            core.recover(unlock=answer == "unlock")
        except ArmNotReady as exc:
            logger.error("recovery failed: %s", exc)
