"""The all-in-one run on the twin: every node in one process, each with its own loopback Zenoh session.

::

    results = run_twin(TwinRunConfig(robot="sim-ur3", episodes=2, seed=0))

The twin (world, robot, cameras, task) lives in this process; its PyBullet client is shared by the driver's
servo loop, the camera node and the success oracle under one lock. The nodes talk only over Zenoh
(peers on ``tcp/127.0.0.1:<free port>``, scouting off), exactly as they do when started separately.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Literal

import numpy as np

from metadp_deploy.cameras.twin import TwinCamera
from metadp_deploy.data.labels import load_meta_labels
from metadp_deploy.motion.rotations import matrix_to_pose
from metadp_deploy.robots.base import GripperState, Robot, RobotState
from metadp_deploy.robots.ur import UR3, RobotiqGripper
from metadp_deploy.robots.ur.ur3 import SERVO_STREAMS
from metadp_deploy.runtime.deployment import (
    DeploymentConfig,
    NodeDevices,
    build_nodes,
    default_checkpoint,
    kinematics_for_robot,
    load_policy_predictor,
)
from metadp_deploy.runtime.driver import DriverConfig, DriverCore
from metadp_deploy.runtime.episode import EpisodeConfig, EpisodeResult, EpisodeRunner, StepLog
from metadp_deploy.runtime.messages import Keys
from metadp_deploy.runtime.nodes import CameraNode, ControllerNode, DriverNode, PolicyNode, Predictor
from metadp_deploy.runtime.safety import SafetyConfig

logger = logging.getLogger(__name__)

__all__ = [
    "RunStopped",
    "TwinRunConfig",
    "TwinRunReport",
    "default_checkpoint",
    "kinematics_for_robot",
    "run_twin",
    "run_twin_report",
    "twin_nodes",
]


class RunStopped(RuntimeError):
    """The run cannot go on: the arm could not be brought back to a known state (the message says why)."""


@dataclasses.dataclass
class TwinRunReport:
    """What a twin run did.

    Attributes:
        episodes: the episodes run, in order.
        stopped: why the run ended before its last episode (``""`` when it completed).
        emulator: the UR emulator's counters at the end (``dataclasses.asdict`` of its ``ControllerStats``;
            empty without the emulator).
        recoveries: recoveries run between episodes (from a hold or a fault).
        driver_faults: arm faults seen by the driver, by kind.
    """

    episodes: list[EpisodeResult]
    stopped: str = ""
    emulator: dict[str, Any] = dataclasses.field(default_factory=dict)
    recoveries: int = 0
    driver_faults: dict[str, int] = dataclasses.field(default_factory=dict)


#: Camera rate of a lock-step run, frames/s: one free-running capture per day, i.e. triggered captures only.
TRIGGER_ONLY_RATE = 1.0 / 86400.0

DEFAULT_TASK = {"sim-ur3": "peg-insertion", "sim-panda": "square-peg"}


@dataclasses.dataclass(frozen=True)
class TwinRunConfig:
    """Settings of an embedded twin run.

    Attributes:
        robot: ``"sim-ur3"`` or ``"sim-panda"``.
        task: twin task (default: the robot's default task).
        episodes: number of episodes (seeds ``seed .. seed + episodes - 1``).
        seed: first scene seed.
        policy: ``"metadp"`` (the checkpoint) or ``"expert"`` (the twin's scripted expert).
        checkpoint: MetaDP checkpoint folder (default: the packaged default checkpoint).
        device: torch device of the policy.
        episode: episode settings.
        camera_rate: frames per second of the twin cameras with ``realtime`` (they also capture on the
            policy's trigger); lock-step runs capture on the trigger only.
        realtime: pace the twin by the wall clock (default: lock-step, as fast as the CPU allows). Behind
            the emulator, lock-step is its ``lockstep`` clock: one control cycle per reply of the UR client
            (see :mod:`metadp_deploy.sim.ur_emulator.controller`); ``realtime`` is its real-time clock.
        variation: task variation.
        backend: for ``sim-ur3``: ``"emulator"`` (the twin behind the UR controller emulator, driven by the
            project's UR socket client, as a real UR3 is) or ``"direct"`` (the twin robot object, lock-step);
            ``sim-panda`` is always direct. None: emulator for sim-ur3.
        gui: show the twin in PyBullet's GUI window (needs a display).
        auto_unlock: between episodes, let the recovery unlock a protective stop through the emulator's
            dashboard (after the controller's 5 s). Twin only: a real arm's protective stop is the operator's
            to inspect and unlock.
        on_estop: after an episode ended by the e-stop: ``"wait"`` for its release (up to ``estop_wait`` s,
            None: indefinitely), or ``"end"`` the run (the summary is still printed).
        estop_wait: longest wait for an e-stop release, s (None: no limit).
        inject: called as ``inject(nodes, episode_index)`` before each episode (fault injection; see
            :mod:`metadp_deploy.runtime.faults`).
        seeds: the scene seeds to run, in order (overrides ``seed``/``episodes``; e.g. those a resumed
            ``eval --out`` has not run yet).
        recovery: follow the task's recovery rules (``meta_labels.toml``: back to an earlier stage on what
            the robot measures after an arrival; see :class:`metadp_deploy.data.labels.Recovery`).
        approach: follow the task's approach rules (``meta_labels.toml``: a stage's keypose keeps parts of
            the TCP pose it starts from; see :class:`metadp_deploy.data.labels.ApproachRule`).
        frames: capture one RGB frame of the first twin camera at the start and after every keypose
            (:attr:`EpisodeResult.frames`, for rollout GIFs).
        servo_stream: the UR client's servo stream behind the emulator (``UR3Config.servo_stream``):
            ``"python"`` or ``"native"`` (the Rust thread that never takes the GIL). ``"native"`` needs the
            emulator backend on its real-time clock (``realtime``): the lock-step clock runs a cycle when the
            Python client's servo loop has answered the last frame, which the native thread does not report.
    """

    robot: str = "sim-ur3"
    task: str | None = None
    episodes: int = 1
    seed: int = 0
    policy: Literal["metadp", "expert"] = "metadp"
    checkpoint: Path | None = None
    device: str = "cpu"
    episode: EpisodeConfig = dataclasses.field(default_factory=EpisodeConfig)
    driver: DriverConfig | None = None
    camera_rate: float = 1.0
    realtime: bool = False
    variation: int = 0
    backend: Literal["emulator", "direct"] | None = None
    gui: bool = False
    auto_unlock: bool = False
    on_estop: Literal["wait", "end"] = "wait"
    estop_wait: float | None = None
    inject: Callable[[Any, int], None] | None = None
    seeds: tuple[int, ...] = ()
    recovery: bool = False
    approach: bool = False
    frames: bool = False
    servo_stream: Literal["python", "native"] = "python"


@dataclasses.dataclass
class TwinNodes:
    """Everything :func:`twin_nodes` started (close with :meth:`close`)."""

    env: Any
    lock: Any
    core: DriverCore
    driver: DriverNode
    camera: CameraNode
    policy: PolicyNode
    controller: ControllerNode
    predictor: Predictor
    keys: Keys
    emulator: Any = None
    client: Robot | None = None

    def close(self) -> None:
        for node in (self.controller, self.policy, self.camera, self.driver):
            with contextlib.suppress(Exception):
                node.close()
        if self.client is not None:
            with contextlib.suppress(Exception):
                self.client.disconnect()
        if self.emulator is not None:
            with contextlib.suppress(Exception):
                self.emulator.close()
        with contextlib.suppress(Exception):
            self.env.close()

    def recover(self, *, auto_unlock: bool = False) -> bool:
        """Bring the arm back to ``IDLE`` if it holds or faulted (``DriverCore.recover``); True if it had to.

        Raises:
            RunStopped: the recovery failed (e.g. a protective stop without ``auto_unlock``).
        """
        from metadp_deploy.runtime.arm_state import ArmState
        from metadp_deploy.runtime.driver import ArmNotReady

        st = self.core.arm.status
        if st.state is ArmState.IDLE:
            return False
        logger.warning("recovering the arm from %s (%s)", st.label, st.cause)
        try:
            self.core.recover(unlock=auto_unlock)
        except ArmNotReady as exc:
            hint = "" if auto_unlock else " (the twin unlocks a protective stop only with --auto-unlock)"
            raise RunStopped(f"the arm could not be recovered from {st.label}: {exc}{hint}") from exc
        return True

    def reset(self, seed: int, variation: int = 0, *, auto_unlock: bool = False) -> tuple[str, ...]:
        """New scene; the driver re-reads the robot and the expert (if any) restarts.

        Behind the emulator the arm first drives home through the UR client (as an operator's reset would),
        then the scene's objects are re-placed. A hold or fault is recovered first (:meth:`recover`); a fault
        during homing is recovered once more.

        Raises:
            RunStopped: the arm cannot be recovered or homed.
        """
        from metadp_deploy.runtime.driver import ArmNotReady

        if self.emulator is not None:
            for attempt in range(2):
                self.recover(auto_unlock=auto_unlock)
                try:
                    self.core.move_joints(self.env.task.home)
                    break
                except ArmNotReady as exc:
                    if attempt == 1:
                        raise RunStopped(f"homing failed twice: {exc}") from exc
                    logger.warning("homing failed (%s); recovering and trying again", exc)
            with self.lock:
                self.env.task.reset(seed, variation)
                instructions: tuple[str, ...] = self.env.task.instructions
            self.core.resync()
        else:
            self.recover(auto_unlock=auto_unlock)
            with self.lock:
                instructions = self.env.reset(seed, variation)
                self.core.resync()
        reset = getattr(self.predictor, "reset", None)
        if callable(reset):
            reset()
        return instructions


def _load_predictor(cfg: TwinRunConfig, env: Any, lock: Any) -> Predictor:
    from metadp_deploy.runtime.predictor import ExpertPredictor

    names = tuple(c.name for c in env.cameras)
    if cfg.policy == "expert":
        if cfg.episode.steps:
            raise ValueError(
                "--denoise-steps: the scripted expert has no denoising steps (use it with --policy metadp)"
            )
        return ExpertPredictor(env.task, names, lock)
    pred = load_policy_predictor(cfg.checkpoint, cfg.device, cfg.episode.steps, robot=cfg.robot)
    missing = [n for n in pred.camera_names if n not in names]
    if missing:
        ckpt = cfg.checkpoint if cfg.checkpoint is not None else default_checkpoint(cfg.robot)
        raise ValueError(f"checkpoint {ckpt}: it needs camera(s) {missing}, the twin rig has {list(names)}")
    return pred


def twin_nodes(cfg: TwinRunConfig, *, predictor: Predictor | None = None) -> TwinNodes:
    """Build the twin and start the four nodes on a fresh loopback port (see the module docstring)."""
    from metadp_deploy.sim.env import TwinEnv

    task = cfg.task or DEFAULT_TASK.get(cfg.robot)
    if task is None:
        raise ValueError(f"robot: expected 'sim-ur3' or 'sim-panda', got {cfg.robot!r}")
    backend = cfg.backend or ("emulator" if cfg.robot == "sim-ur3" else "direct")
    if backend == "emulator" and cfg.robot != "sim-ur3":
        raise ValueError(f"backend: the UR emulator drives sim-ur3 only, got robot {cfg.robot!r}")
    _check_servo_stream(cfg, backend)
    from metadp_deploy.sim.world import SimConfig

    # Behind the emulator its clock paces the twin (lock-step or real time); the twin robot object's own
    # pacing is for the direct backend.
    env = TwinEnv(
        task,
        robot=cfg.robot,
        realtime=cfg.realtime and backend == "direct",
        sim_config=SimConfig(gui=cfg.gui),
    )
    lock = threading.RLock()
    emulator: Any = None
    client: Robot | None = None
    try:
        # The policy first: loading it holds the interpreter for seconds, which would starve the UR client's
        # servo thread (and let the control program's read timeout end it) if the emulator already ran.
        pred = predictor if predictor is not None else _load_predictor(cfg, env, lock)
        if backend == "emulator":
            emulator, client = _start_emulator(env, lock, cfg)
            robot: Robot = client
            robot_lock: Any = None  # the emulator steps the world under ``lock`` on its own clock
        else:
            env.reset(cfg.seed, cfg.variation)
            with lock:
                env.robot.wait_state()
            robot, robot_lock = env.robot, lock
        # All nodes share one process (and its GIL) with the physics and the network: a heartbeat can be
        # late under CPU load without any node having failed, so the embedded run's watchdog is lenient.
        # Lock-step (either backend): an idle arm's cycles are paced by the wall clock, so the twin does not
        # spin while the policy computes.
        dcfg = cfg.driver or DriverConfig(
            safety=SafetyConfig(watchdog_timeout=2.0), pace_idle=not cfg.realtime
        )
        rng = np.random.default_rng(cfg.seed)
        sources = [TwinCamera(c, lock=lock, rng=rng) for c in env.cameras]
        # Lock-step: the cameras capture only on the policy's trigger (and once at start), so their depth
        # noise draws do not depend on when a free-running capture fell.
        rate = cfg.camera_rate if cfg.realtime else TRIGGER_ONLY_RATE

        def tie_clock(core: DriverCore) -> None:
            # The twin's time also stands still while the arm is idle (between an arrival and the next
            # target: the policy computing, the episode's bookkeeping), so the scene a prediction sees does
            # not depend on how long the host took. Motions, gripper phases, recoveries and homing step it.
            if emulator is not None and not cfg.realtime and isinstance(client, _TwinUR3):
                emulator.controller.lockstep_gate = _HostGate(client, core)
                emulator.controller.lockstep_pause = lambda: core.mode == "idle"

        built = build_nodes(
            DeploymentConfig(driver=dcfg, camera_rate=rate, camera_trigger=True),
            NodeDevices(robot=robot, robot_lock=robot_lock, sources=sources, predictor=pred),
            on_core=tie_clock,
        )
    except BaseException:
        if client is not None:
            client.disconnect()
        if emulator is not None:
            emulator.close()
        env.close()
        raise
    core, driver, camera, policy, controller = (
        built.core,
        built.driver,
        built.camera,
        built.policy,
        built.controller,
    )
    if core is None or driver is None or camera is None or policy is None or controller is None:
        built.close()
        env.close()
        raise RuntimeError("build_nodes did not start the four nodes of the twin run")
    nodes = TwinNodes(
        env,
        lock,
        core,
        driver,
        camera,
        policy,
        controller,
        pred,
        built.keys,
        emulator,
        client,
    )
    deadline = time.monotonic() + 10.0
    while core.watchdog.expired() and time.monotonic() < deadline:
        time.sleep(0.05)
    if core.watchdog.expired():
        nodes.close()
        raise RuntimeError(f"nodes did not come up: {core.watchdog.expired()}")
    arm = core.wait_connected(10.0)
    if arm.label == "disconnected":
        nodes.close()
        raise RuntimeError("the driver judged no robot state frame within 10 s")
    return nodes


def _check_servo_stream(cfg: TwinRunConfig, backend: str) -> None:
    """Refuse a servo stream the run cannot use (ValueError naming the field and why)."""
    if cfg.servo_stream not in SERVO_STREAMS:
        raise ValueError(f"servo_stream: expected one of {SERVO_STREAMS}, got {cfg.servo_stream!r}")
    if cfg.servo_stream == "native" and backend != "emulator":
        raise ValueError(
            f"servo_stream: the native servo stream is the UR client's; the {backend} backend of "
            f"{cfg.robot} has none (use the emulator backend of sim-ur3)"
        )
    if cfg.servo_stream == "native" and not cfg.realtime:
        raise ValueError(
            "servo_stream: the native servo stream needs the emulator's real-time clock (realtime); the "
            "lock-step clock runs a cycle when the Python servo loop has answered the last frame, which the "
            "native stream's own thread does not report"
        )


class _TwinUR3(UR3):
    """The project's UR3 client, unchanged, for the lock-step twin: it tells the emulator's lock-step clock
    when its user (the driver's servo loop) waits for the next state frame (the twin run's host gate,
    :class:`_HostGate`), and reads the gripper (the same Robotiq requests as its polling thread) for each
    frame it returns, so the gripper width the driver judges belongs to that frame's cycle, not to whenever
    the polling thread last ran."""

    #: the frame count a running ``wait_state`` waits to see change (-1: no call waiting)
    waiting_at = -1
    on_wait: Callable[[], None] | None = None

    def wait_state(self, timeout: float | None = None) -> RobotState:
        # The flag is set under the client's own condition, which wait_state takes (re-entrantly) to read the
        # frame count it waits on: the clock cannot slip a frame in between.
        with self._cond:
            self.waiting_at = self._frames
            if self.on_wait is not None:
                self.on_wait()
            try:
                state = super().wait_state(timeout)
            finally:
                self.waiting_at = -1
        g = self.gripper
        if g is None or not g.connected:
            return state
        try:
            pos, obj = g.get("POS"), g.get("OBJ")
        except (ConnectionError, RuntimeError, OSError):
            return state  # the polling thread marks the gripper stale and reconnects
        grip = GripperState(
            width=RobotiqGripper.position_to_width(pos),
            is_open=state.gripper.is_open,
            object_detected=obj in (1, 2),
        )
        return dataclasses.replace(state, gripper=grip)


class _HostGate:
    """Lock-step twin: the emulator runs the next cycle once the driver's servo loop has answered the last
    frame and waits for the next one (or does not command the arm: a fault, a recovery, the e-stop), so every
    frame reaches the driver and each reply carries the setpoint computed from the frame before."""

    COMMANDING = ("idle", "moving", "holding")

    def __init__(self, client: _TwinUR3, core: DriverCore) -> None:
        self.client = client
        self.core = core

    def __call__(self) -> bool:
        c = self.client
        return c.waiting_at == c._frames or self.core.mode not in self.COMMANDING


def _start_emulator(env: Any, lock: Any, cfg: TwinRunConfig) -> tuple[Any, Robot]:
    """The twin's UR3 behind the UR controller emulator (loopback, free ports) and a connected UR3 client."""
    from metadp_deploy.sim.ur_emulator.emulator import EmulatorConfig, EmulatorPorts, UREmulator
    from metadp_deploy.sim.ur_emulator.plants import TwinPlant

    with lock:
        env.task.reset(cfg.seed, cfg.variation)
    clock = "realtime" if cfg.realtime else "lockstep"
    emulator = UREmulator(
        EmulatorConfig(ports=EmulatorPorts.free(), clock=clock), plant=TwinPlant(env.robot.plant, lock=lock)
    )
    emulator.start()
    try:
        # Camera renders hold the twin's lock and pause the emulator's clock for tens of ms: allow late
        # frames, and the longest read timeout the control program accepts.
        client = (_TwinUR3 if clock == "lockstep" else UR3)(
            emulator.client_config(stale_periods=60.0, read_timeout_ms=200, servo_stream=cfg.servo_stream)
        )
        if isinstance(client, _TwinUR3):
            client.on_wait = emulator.controller.wake
        client.connect()
    except BaseException:
        emulator.close()
        raise
    return emulator, client


def run_twin(
    cfg: TwinRunConfig,
    *,
    predictor: Predictor | None = None,
    on_episode: Callable[[EpisodeResult], None] | None = None,
    on_step: Callable[[StepLog], None] | None = None,
    recorder: Any = None,
) -> list[EpisodeResult]:
    """Run ``cfg.episodes`` seeded episodes on the twin through the nodes; returns their results (see
    :func:`run_twin_report` for the run's report)."""
    return run_twin_report(
        cfg, predictor=predictor, on_episode=on_episode, on_step=on_step, recorder=recorder
    ).episodes


def run_twin_report(
    cfg: TwinRunConfig,
    *,
    predictor: Predictor | None = None,
    on_episode: Callable[[EpisodeResult], None] | None = None,
    on_step: Callable[[StepLog], None] | None = None,
    recorder: Any = None,
) -> TwinRunReport:
    """Run ``cfg.episodes`` seeded episodes on the twin through the nodes.

    Each episode ends with an outcome (``success``, ``failure``, ``fault:<kind>``); before the next one the
    arm is recovered (``HOLDING``/``FAULT`` → ``RECOVERING`` → ``IDLE``), driven home and the scene re-placed.
    After an e-stop the run waits for the release (``on_estop``). When the arm cannot be recovered the run
    ends early with ``stopped`` set; the episodes already run are kept. Set-up errors raise.

    ``recorder`` (a :class:`~metadp_deploy.runtime.recording.RerunRecorder`) is attached to the controller's
    session and records everything the nodes exchange.
    """
    nodes = twin_nodes(cfg, predictor=predictor)
    report = TwinRunReport(episodes=[])
    if recorder is not None:
        recorder.attach(nodes.controller.session, nodes.keys, auth=nodes.controller.auth)
    faults: dict[str, int] = {}

    def count_fault(old: Any, new: Any) -> None:
        if new.state.value == "fault":
            faults[new.kind] = faults.get(new.kind, 0) + 1

    nodes.core.arm.add_listener(count_fault)
    try:
        seeds = cfg.seeds or tuple(cfg.seed + i for i in range(cfg.episodes))
        for i, seed in enumerate(seeds):
            try:
                _wait_estop_release(nodes, cfg)
                if nodes.core.arm.status.state.value != "idle":
                    report.recoveries += 1
                instructions = nodes.reset(seed, cfg.variation, auto_unlock=cfg.auto_unlock)
            except RunStopped as exc:
                report.stopped = str(exc)
                logger.error("run stopped before episode seed=%d: %s", seed, exc)
                break
            except Exception as exc:  # the run still reports the episodes it ran
                report.stopped = f"reset before episode seed={seed} failed: {type(exc).__name__}: {exc}"
                logger.exception("run stopped: %s", report.stopped)
                break
            task = nodes.env.task

            def success(t: Any = task) -> bool:
                with nodes.lock:
                    return bool(t.success())

            def reference(stage: int, t: Any = task) -> np.ndarray | None:
                return expert_keypose(t, stage, nodes.lock)

            def ground_truth(t: Any = task) -> dict[str, float] | None:
                with nodes.lock:
                    truth: dict[str, float] | None = t.ground_truth()
                return truth

            frames: list[np.ndarray] = []
            step_hook = on_step
            if cfg.frames:
                frames.append(_snapshot(nodes))

                def step_hook(log: StepLog, user: Any = on_step, out: list[np.ndarray] = frames) -> None:
                    out.append(_snapshot(nodes))
                    if user is not None:
                        user(log)

            runner = EpisodeRunner(
                nodes.controller,
                task.stage_label,
                instructions[0],
                success=success,
                config=dataclasses.replace(cfg.episode, max_keyposes=min(cfg.episode.max_keyposes, 25)),
                on_step=step_hook,
                reference=reference,
                ground_truth=ground_truth,
                diagnose=task.diagnose,
                recovery=load_meta_labels().schedule(task.name) if cfg.recovery else None,
                approach=load_meta_labels().schedule(task.name) if cfg.approach else None,
            )
            if cfg.inject is not None:
                cfg.inject(nodes, i)
            if recorder is not None:
                recorder.begin_episode(i, seed)
            try:
                res = runner.run(seed)
            except KeyboardInterrupt:
                nodes.core.engage_estop("operator interrupt")
                report.stopped = f"interrupted by the operator during episode seed={seed}"
                logger.error("%s", report.stopped)
                break
            res.frames = frames
            report.episodes.append(res)
            if on_episode is not None:
                on_episode(res)
        if not report.stopped:
            try:  # leave the arm in a known state: recovered and at rest
                _wait_estop_release(nodes, cfg)
                nodes.recover(auto_unlock=cfg.auto_unlock)
            except RunStopped as exc:
                logger.warning("after the last episode: %s", exc)
    finally:
        if nodes.emulator is not None:
            report.emulator = dataclasses.asdict(nodes.emulator.controller.stats())
        report.driver_faults = dict(faults)
        nodes.close()
    return report


def _snapshot(nodes: TwinNodes) -> np.ndarray:
    """An ``(H, W, 3)`` uint8 RGB frame of the first twin camera (noise-free), rendered under the lock."""
    with nodes.lock:
        return np.asarray(nodes.env.cameras[0].render(np.random.default_rng(0)).rgb, np.uint8)


def _wait_estop_release(nodes: TwinNodes, cfg: TwinRunConfig) -> None:
    """Wait for the e-stop latch to be released (``on_estop="wait"``) or stop the run (``"end"``)."""
    core = nodes.core
    if not core.estop.engaged:
        return
    if cfg.on_estop == "end":
        raise RunStopped(f"e-stop engaged ({core.estop.reason}); the run ends (on_estop='end')")
    logger.warning("e-stop engaged (%s): waiting for its release", core.estop.reason)
    deadline = None if cfg.estop_wait is None else time.monotonic() + cfg.estop_wait
    while core.estop.engaged:
        if deadline is not None and time.monotonic() > deadline:
            raise RunStopped(f"the e-stop was not released within {cfg.estop_wait} s")
        time.sleep(0.05)
    logger.warning("e-stop released; recovering")


def expert_keypose(task: Any, stage: int, lock: Any) -> np.ndarray | None:
    """The scripted expert's ``(7,)`` keypose for ``stage`` from the task's current scene (None when the
    expert has fewer stages or cannot plan from this state, e.g. after a failed grasp)."""
    with lock:
        try:
            kp = None
            for i, kp in enumerate(task.expert()):
                if i == stage:
                    return np.asarray(matrix_to_pose(kp.T_base_tcp), np.float64)
        except Exception as exc:  # the expert reads the live scene; any failure only loses the diagnostic
            logger.debug("no expert reference for stage %d: %s", stage, exc)
    return None


@contextlib.contextmanager
def started_twin(cfg: TwinRunConfig, *, predictor: Predictor | None = None) -> Iterator[TwinNodes]:
    """Context manager over :func:`twin_nodes`."""
    nodes = twin_nodes(cfg, predictor=predictor)
    try:
        yield nodes
    finally:
        nodes.close()
