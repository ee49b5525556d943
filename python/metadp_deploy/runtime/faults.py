"""Fault injection into the embedded twin run (``metadp-deploy run --inject-faults``, and the tests).

Each :class:`Fault` acts on the real parts of a running :class:`~metadp_deploy.runtime.embedded.TwinNodes`
(the twin's PyBullet arm, the UR controller emulator, the UR client's sockets, the Zenoh nodes, this process)
at a chosen moment of an episode, and says which episode outcomes it may end in. :class:`FaultInjector` is
the ``TwinRunConfig.inject`` hook: before episode ``i`` it arms fault ``i mod len(FAULTS)`` (seeded order),
which fires in a thread while the episode runs.

=====================  ==========================================================================
fault                  what is injected
=====================  ==========================================================================
``collision``          the twin arm's joint motors lose 98 % of their force mid-motion (blocked arm)
``protective_stop``    the controller emulator raises a protective stop mid-motion
``realtime_stall``     the emulator's control clock stands still for 0.5 s (no realtime frames)
``reverse_closed``     the control program's reverse-interface socket is closed mid-motion
``policy_frozen``      the policy node's worker sends no heartbeat for 3 s mid-motion
``camera_frozen``      the camera node's capture blocks for 5 s (no frames, no heartbeat)
``driver_error``       the servo loop raises an exception mid-motion
``estop``              the software e-stop is engaged mid-motion and released 1.5 s later
``process_stall``      the whole process is stopped (SIGSTOP) for 1 s, then continued (SIGCONT)
``workspace``          the next keypose is moved 1 m out of the workspace
``joint_flip``         the next keypose is mirrored through the base axis (needs a shoulder flip)
``emulator_killed``    the UR controller emulator shuts down mid-motion (servers, clock, program)
=====================  ==========================================================================

``emulator_killed`` ends the run (the twin run does not restart the emulator: ``FAULT(link_lost)``, the run
stops with its summary and exit status 3), so :class:`FaultInjector` leaves it out of its rotation.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import subprocess
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from metadp_deploy.runtime.arm_state import ArmState

logger = logging.getLogger(__name__)

__all__ = ["BY_NAME", "FAULTS", "Fault", "FaultInjector", "Injection", "inject_now"]


def _wait_motion(
    nodes: Any, *, after: int, timeout: float, into: float = 0.3, cancel: threading.Event | None = None
) -> bool:
    """Wait until the driver has accepted ``after`` more targets and the arm has been MOVING ``into`` s
    (False on timeout or when ``cancel`` is set, e.g. the episode ended first)."""
    core = nodes.core
    start = core.stats.accepted
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not (cancel is not None and cancel.is_set()):
        if core.stats.accepted >= start + after and core.arm.state is ArmState.MOVING:
            time.sleep(into)
            return True
        time.sleep(0.01)
    return False


def _collision(nodes: Any) -> None:
    arm = nodes.env.robot.plant
    with nodes.lock:
        saved = arm.effort_limits.copy()
        arm.effort_limits = saved * 0.02
    deadline = time.monotonic() + 4.0
    while nodes.core.arm.state is ArmState.MOVING and time.monotonic() < deadline:
        time.sleep(0.002)
    with nodes.lock:
        arm.effort_limits = saved


def _protective_stop(nodes: Any) -> None:
    nodes.emulator.controller.trigger_protective_stop("injected: collision detected")


def _realtime_stall(nodes: Any) -> None:
    with nodes.emulator.plant.lock:  # the controller's clock cannot step the plant: no frames
        time.sleep(0.5)


def _reverse_closed(nodes: Any) -> None:
    prog = nodes.emulator.controller._program
    if prog is not None:
        prog[0].close_sockets()


def _policy_frozen(nodes: Any) -> None:
    nodes.policy.heartbeats_enabled = False
    time.sleep(3.0)
    nodes.policy.heartbeats_enabled = True


def _camera_frozen(nodes: Any) -> None:
    release = threading.Event()
    sources = nodes.camera.sources
    originals = [s.read for s in sources]

    def frozen(orig: Callable[[], Any]) -> Callable[[], Any]:
        def read() -> Any:
            release.wait(5.0)
            return orig()

        return read

    for s in sources:
        s.read = frozen(s.read)
    time.sleep(5.0)
    release.set()
    for s, orig in zip(sources, originals, strict=True):
        s.read = orig


def _driver_error(nodes: Any) -> None:
    core = nodes.core
    original = core._cycle

    def broken(state: Any) -> None:
        core._cycle = original
        raise RuntimeError("injected: servo loop failure")

    core._cycle = broken


def _estop(nodes: Any) -> None:
    nodes.controller.estop(True, "injected e-stop")
    time.sleep(1.5)
    nodes.controller.estop(False)


def _process_stall(nodes: Any) -> None:
    pid = os.getpid()
    proc = subprocess.Popen(["sh", "-c", f"kill -STOP {pid}; sleep 1; kill -CONT {pid}"])
    proc.wait(30)


def _emulator_killed(nodes: Any) -> None:
    nodes.emulator.close()


def _bad_keypose(nodes: Any, change: Callable[[np.ndarray], np.ndarray]) -> None:
    policy = nodes.policy
    original = policy.predictor

    class _Once:
        camera_names = original.camera_names

        def __call__(self, frames: Any, request: Any) -> Any:
            policy.predictor = original
            pose, grip, t_pm, t_pol = original(frames, request)
            return change(np.asarray(pose, dtype=np.float64).copy()), grip, t_pm, t_pol

    policy.predictor = _Once()


def _workspace(nodes: Any) -> None:
    def out(pose: np.ndarray) -> np.ndarray:
        pose[0] += 1.0
        return pose

    _bad_keypose(nodes, out)


def _joint_flip(nodes: Any) -> None:
    def mirror(pose: np.ndarray) -> np.ndarray:
        pose[:2] = -pose[:2]
        return pose

    _bad_keypose(nodes, mirror)


@dataclasses.dataclass(frozen=True)
class Fault:
    """One injectable fault.

    Attributes:
        name: the fault's name (the table in the module docstring).
        act: what it does to the running nodes (blocks until the injection is over).
        during_motion: fire mid-motion (on the second keypose motion of the episode) instead of before the
            first prediction.
        outcomes: the episode outcomes it may end in (``success``/``failure`` when the runtime absorbs it).
        needs_emulator: only behind the UR emulator.
        ends_run: the run cannot go on after it (not in :class:`FaultInjector`'s rotation).
    """

    name: str
    act: Callable[[Any], None]
    during_motion: bool
    outcomes: frozenset[str]
    needs_emulator: bool = False
    ends_run: bool = False


#: Outcomes of an episode whose fault the runtime absorbs: the episode's own result, including the twin's own
#: collisions (the arm behind the emulator is sometimes blocked 5 cm behind the expert's motion on this
#: loaded VM, also with the code before the state machine).
_ABSORBED = frozenset({"success", "failure", "fault:tracking"})

#: Every fault, in the order of the module docstring's table.
FAULTS: tuple[Fault, ...] = (
    Fault("collision", _collision, True, frozenset({"fault:tracking"}), needs_emulator=True),
    Fault(
        "protective_stop", _protective_stop, True, frozenset({"fault:protective_stop"}), needs_emulator=True
    ),
    Fault("realtime_stall", _realtime_stall, True, _ABSORBED | {"fault:link_lost"}, needs_emulator=True),
    Fault("reverse_closed", _reverse_closed, True, frozenset({"fault:program_ended"}), needs_emulator=True),
    Fault("policy_frozen", _policy_frozen, True, frozenset({"fault:watchdog"})),
    Fault("camera_frozen", _camera_frozen, False, frozenset({"fault:no_frames"})),
    Fault("driver_error", _driver_error, True, frozenset({"fault:driver_error"})),
    Fault("estop", _estop, True, frozenset({"fault:estop"})),
    # A real controller keeps its clock while the host is stopped: the program's 50 ms read timeout ends it
    # (fault:program_ended). The twin's emulator runs in the stopped process, so after SIGCONT it is a race
    # whether its program thread or the host's servo thread runs first: absorbed, or the program ended.
    Fault("process_stall", _process_stall, True, _ABSORBED | {"fault:watchdog", "fault:program_ended"}),
    Fault("workspace", _workspace, False, _ABSORBED),
    Fault("joint_flip", _joint_flip, False, _ABSORBED),
    Fault(
        "emulator_killed",
        _emulator_killed,
        True,
        frozenset({"fault:link_lost"}),
        needs_emulator=True,
        ends_run=True,
    ),
)

BY_NAME = {f.name: f for f in FAULTS}


@dataclasses.dataclass
class Injection:
    """One fired (or pending) fault: ``fired`` is the ``time.monotonic()`` it was injected (nan: not yet or
    never, e.g. no motion came), ``thread`` the thread that fires it."""

    fault: Fault
    thread: threading.Thread | None = None
    fired: float = float("nan")
    cancel: threading.Event = dataclasses.field(default_factory=threading.Event)


def inject_now(nodes: Any, fault: Fault, *, timeout: float = 60.0) -> Injection:
    """Fire ``fault`` into the running ``nodes`` from a thread (mid-motion if the fault says so)."""
    inj = Injection(fault)

    def run() -> None:
        if fault.during_motion and not _wait_motion(nodes, after=2, timeout=timeout, cancel=inj.cancel):
            logger.warning("fault %s: not injected (no second motion in its episode)", fault.name)
            return
        logger.warning("injecting fault: %s", fault.name)
        inj.fired = time.monotonic()
        try:
            fault.act(nodes)
        except Exception:
            logger.exception("fault %s: injection failed", fault.name)

    inj.thread = threading.Thread(target=run, name=f"inject-{fault.name}", daemon=True)
    inj.thread.start()
    return inj


class FaultInjector:
    """``TwinRunConfig.inject``: one fault per episode, in a seeded order of :data:`FAULTS`.

    Attributes:
        injected: the names of the faults armed, one per episode so far.
    """

    def __init__(self, seed: int = 0, faults: tuple[Fault, ...] = FAULTS) -> None:
        order = list(faults)
        np.random.default_rng(seed).shuffle(order)
        self.faults = tuple(order)
        self.injected: list[str] = []
        self.injections: list[Injection] = []

    def __call__(self, nodes: Any, episode: int) -> None:
        usable = [
            f for f in self.faults if not f.ends_run and (nodes.emulator is not None or not f.needs_emulator)
        ]
        fault = usable[episode % len(usable)]
        for earlier in self.injections:  # a fault never leaks into the next episode
            earlier.cancel.set()
            if earlier.thread is not None:
                earlier.thread.join(10.0)
        self.injected.append(fault.name)
        self.injections.append(inject_now(nodes, fault))
