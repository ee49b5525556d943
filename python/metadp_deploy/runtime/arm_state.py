"""The arm and driver state machine: one place that says whether the arm may be commanded, and why not.

::

    DISCONNECTED ──connected──▶ IDLE ──target──▶ MOVING ──arrived──▶ IDLE
                                 ▲                │  │
                                 │        watchdog│  │tracking error, protective stop,
                                 │  brake / IK    ▼  ▼link lost, program ended, e-stop, driver error
                                 │             HOLDING ──────────▶ FAULT(kind)
                                 │   (heartbeats back: IDLE)          │ recover() (explicit)
                                 └──────────── RECOVERING ◀───────────┘

- ``IDLE``: the robot is commandable and holds its position; a target may be submitted.
- ``MOVING``: a motion (a keypose or a homing move) is running.
- ``HOLDING``: the robot holds under the host's control, but no target is accepted: a watchdog brake (clears
  itself when the heartbeats return), an IK failure during a motion, or a stale gripper state at arrival
  (cleared by ``DriverCore.recover()``).
- ``FAULT``: the host does not control the arm (the controller stopped it, the program ended, the link is
  down, the e-stop latch is engaged, or the driver loop failed). Only an explicit recovery leaves it.
- ``RECOVERING``: an explicit recovery runs (unlock when allowed, restart the control program from the
  measured joints); it ends in ``IDLE`` or back in ``FAULT``.

Every transition is logged with its cause; in ``HOLDING``, ``FAULT``, ``RECOVERING`` and ``DISCONNECTED`` the
driver refuses every target with :meth:`ArmStateMachine.refusal` (state and cause).
"""

from __future__ import annotations

import dataclasses
import enum
import logging
import threading
import time
from collections.abc import Callable

logger = logging.getLogger(__name__)

__all__ = ["ARM_STATE_LABELS", "FAULT_KINDS", "ArmState", "ArmStateMachine", "ArmStatus", "IllegalTransition"]


class ArmState(enum.Enum):
    """The driver's view of the arm (see the module docstring)."""

    DISCONNECTED = "disconnected"
    IDLE = "idle"
    MOVING = "moving"
    HOLDING = "holding"
    FAULT = "fault"
    RECOVERING = "recovering"


#: Kinds of ``FAULT`` (the ``fault:<kind>`` outcome of an episode).
FAULT_KINDS = (
    "protective_stop",
    "emergency_stop",
    "estop",
    "link_lost",
    "program_ended",
    "tracking",
    "driver_error",
)

#: Every value the wire field ``RobotStateMsg.arm_state`` may hold.
ARM_STATE_LABELS = tuple(
    [s.value for s in ArmState if s is not ArmState.FAULT] + [f"fault:{k}" for k in FAULT_KINDS]
)

_ALLOWED: dict[ArmState, frozenset[ArmState]] = {
    ArmState.DISCONNECTED: frozenset({ArmState.IDLE, ArmState.FAULT}),
    ArmState.IDLE: frozenset({ArmState.MOVING, ArmState.HOLDING, ArmState.FAULT, ArmState.DISCONNECTED}),
    ArmState.MOVING: frozenset({ArmState.IDLE, ArmState.HOLDING, ArmState.FAULT, ArmState.DISCONNECTED}),
    ArmState.HOLDING: frozenset({ArmState.IDLE, ArmState.FAULT, ArmState.RECOVERING, ArmState.DISCONNECTED}),
    ArmState.FAULT: frozenset({ArmState.FAULT, ArmState.RECOVERING, ArmState.DISCONNECTED}),
    ArmState.RECOVERING: frozenset({ArmState.IDLE, ArmState.FAULT, ArmState.DISCONNECTED}),
}


class IllegalTransition(RuntimeError):
    """A transition the state machine does not allow (a driver bug, never a robot condition)."""


@dataclasses.dataclass(frozen=True)
class ArmStatus:
    """The current state.

    Attributes:
        state: the state.
        kind: for ``FAULT``: one of :data:`FAULT_KINDS`; for ``HOLDING``: what holds (``watchdog``,
            ``gripper``); else ``""``.
        cause: human-readable cause of the last transition.
        since: ``time.monotonic()`` of the transition, s.
    """

    state: ArmState
    kind: str = ""
    cause: str = ""
    since: float = 0.0

    @property
    def label(self) -> str:
        """``"idle"``, ``"moving"``, …, ``"fault:protective_stop"`` (the wire field)."""
        return f"fault:{self.kind}" if self.state is ArmState.FAULT else self.state.value


class ArmStateMachine:
    """Thread-safe holder of the :class:`ArmStatus`; every change goes through :meth:`to`.

    Args:
        on_change: called (outside the lock) with ``(old, new)`` after every transition.
        history: how many transitions :attr:`transitions` keeps.
    """

    def __init__(
        self, on_change: Callable[[ArmStatus, ArmStatus], None] | None = None, *, history: int = 256
    ) -> None:
        self._lock = threading.Lock()
        self._status = ArmStatus(ArmState.DISCONNECTED, cause="not connected yet", since=time.monotonic())
        self._listeners: list[Callable[[ArmStatus, ArmStatus], None]] = (
            [] if on_change is None else [on_change]
        )
        self._history = history
        self.transitions: list[tuple[ArmStatus, ArmStatus]] = []

    @property
    def status(self) -> ArmStatus:
        with self._lock:
            return self._status

    @property
    def state(self) -> ArmState:
        with self._lock:
            return self._status.state

    def to(self, state: ArmState, cause: str, *, kind: str = "") -> bool:
        """Move to ``state`` because of ``cause``; returns False (and does nothing) when already there with
        the same kind.

        Raises:
            IllegalTransition: the transition is not in the diagram (e.g. ``FAULT → IDLE`` without a
                recovery), or a fault without a known kind.
        """
        if state is ArmState.FAULT and kind not in FAULT_KINDS:
            raise IllegalTransition(f"fault kind {kind!r} is not one of {list(FAULT_KINDS)}")
        with self._lock:
            old = self._status
            if old.state is state and old.kind == kind:
                return False
            if state not in _ALLOWED[old.state]:
                raise IllegalTransition(f"arm state {old.label} → {state.value} is not allowed ({cause})")
            new = ArmStatus(state, kind, cause, time.monotonic())
            self._status = new
            self.transitions.append((old, new))
            if len(self.transitions) > self._history:
                del self.transitions[: self._history // 2]
        log = logger.warning if state in (ArmState.FAULT, ArmState.HOLDING) else logger.info
        log("arm state %s → %s: %s", old.label, new.label, cause)
        for fn in list(self._listeners):
            try:
                fn(old, new)
            except Exception:
                logger.exception("arm state callback failed")
        return True

    def add_listener(self, fn: Callable[[ArmStatus, ArmStatus], None]) -> None:
        """Call ``fn(old, new)`` after every transition (outside the lock)."""
        self._listeners.append(fn)

    def fault(self, kind: str, cause: str) -> bool:
        """Enter ``FAULT(kind)`` (allowed from every state: a fault can happen at any time; a second
        fault while faulted replaces the kind, e.g. the link drops during a protective stop); False if already
        so."""
        return self.to(ArmState.FAULT, cause, kind=kind)

    def refusal(self) -> str | None:
        """Why a target must be refused now (``"fault:protective_stop: <cause>"``), or None in ``IDLE``."""
        st = self.status
        if st.state is ArmState.IDLE:
            return None
        if st.state is ArmState.MOVING:
            return "moving: a motion is still running"
        label = st.label if st.state is not ArmState.HOLDING else f"holding:{st.kind}"
        return f"{label}: {st.cause}"
