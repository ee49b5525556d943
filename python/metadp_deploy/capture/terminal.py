"""The terminal UI of a capture session: what comes next, the live robot pose, and the operator's keys.

Keys (single key presses on a terminal, or one line per command when stdin is not a terminal):

- ``Enter`` / ``space``: record this keypose
- ``r``: redo the last recorded keypose
- ``d``: discard the episode (asks for confirmation)
- ``q``: quit (the unfinished episode is not written; the next session continues after the last one)

While waiting for a key the status line shows the TCP position (mm), its rotation vector (deg) and the
gripper opening, refreshed several times a second.
"""

from __future__ import annotations

import contextlib
import os
import select
import sys
from collections.abc import Callable, Iterator, Sequence
from typing import IO

import numpy as np

from metadp_deploy.capture.session import Action, Prompt
from metadp_deploy.capture.tasks import CaptureTask
from metadp_deploy.robots.base import RobotState

_KEYS = {
    "\r": Action.RECORD,
    "\n": Action.RECORD,
    " ": Action.RECORD,
    "": Action.RECORD,
    "r": Action.REDO,
    "d": Action.DISCARD,
    "q": Action.QUIT,
}


def format_state(state: RobotState) -> str:
    """One status line: TCP position (mm), rotation vector (deg), gripper width (mm) and joint speed."""
    from metadp_deploy.calibration.geometry import matrix_to_rotvec, quat_to_matrix

    p = np.asarray(state.tcp_pose, dtype=np.float64)
    rv = np.degrees(matrix_to_rotvec(quat_to_matrix(p[3:])))
    moving = float(np.abs(state.qd).max()) if len(state.qd) else 0.0
    grip = "open" if state.gripper.is_open else ("holding" if state.gripper.object_detected else "closed")
    return (
        f"TCP x {p[0] * 1e3:7.1f} y {p[1] * 1e3:7.1f} z {p[2] * 1e3:7.1f} mm | "
        f"rv {rv[0]:6.1f} {rv[1]:6.1f} {rv[2]:6.1f} deg | gripper {state.gripper.width * 1e3:5.1f} mm "
        f"{grip} | "
        f"{'MOVING' if moving > 2e-3 else 'at rest'}"
    )


class TerminalOperator:
    """A person at the terminal guiding the arm (freedrive) and pressing keys.

    Args:
        stdin, stdout: streams (default: the process's); with a non-terminal stdin one line is one key.
        refresh_s: status line refresh period, seconds.
    """

    name = "terminal"

    def __init__(
        self, stdin: IO[str] | None = None, stdout: IO[str] | None = None, *, refresh_s: float = 0.2
    ) -> None:
        self.stdin = stdin if stdin is not None else sys.stdin
        self.stdout = stdout if stdout is not None else sys.stdout
        self.refresh_s = refresh_s

    # ---- key input ------------------------------------------------------------------------------------
    def _is_tty(self) -> bool:
        try:
            return self.stdin.isatty()
        except (AttributeError, ValueError):
            return False

    @contextlib.contextmanager
    def _raw(self) -> Iterator[None]:
        if not self._is_tty():
            yield
            return
        import termios
        import tty

        fd = self.stdin.fileno()
        old = termios.tcgetattr(fd)
        try:
            tty.setcbreak(fd)
            yield
        finally:
            termios.tcsetattr(fd, termios.TCSADRAIN, old)

    def _read_key(self, live: Callable[[], RobotState] | None) -> str:
        if not self._is_tty():
            line = self.stdin.readline()
            if line == "":
                return "q"  # end of input: quit
            return line.strip().lower()[:1]
        with self._raw():
            while True:
                if live is not None:
                    self._write("\r\x1b[2K  " + format_state(live()))
                ready, _, _ = select.select([self.stdin], [], [], self.refresh_s)
                if ready:
                    ch = os.read(self.stdin.fileno(), 1).decode(errors="ignore")
                    self._write("\n")
                    return ch.lower()

    def _write(self, text: str) -> None:
        self.stdout.write(text)
        self.stdout.flush()

    def _ask(self, live: Callable[[], RobotState] | None) -> Action:
        while True:
            key = self._read_key(live)
            action = _KEYS.get(key)
            if action is not None:
                return action
            self._write(
                f"  unknown key {key!r}: Enter = record, r = redo last, d = discard episode, q = quit\n"
            )

    # ---- operator protocol ----------------------------------------------------------------------------
    def begin_episode(self, episode: int, task: CaptureTask, reverse: bool) -> Action:
        """Explain the set-up of the episode and wait for Enter (or q)."""
        order = " → ".join(k.name for k in task.order(reverse))
        self._write(
            f"\n=== episode {episode} of {task.name!r} ({'reverse' if reverse else 'forward'} order: "
            f"{order})\n"
        )
        if reverse:
            last = task.keyposes[-1].name
            self._write(
                f"  put the object in the gripper at its final pose ({last}), fingers around it; the "
                "gripper will\n"
                "  close when you press Enter. Then guide the arm backwards through the keyposes.\n"
            )
        else:
            self._write("  set up the scene, then guide the arm through the keyposes in order.\n")
        self._write("  [Enter] start   [q] quit\n")
        while True:
            key = self._read_key(None)
            if key in ("", "\r", "\n", " "):
                return Action.RECORD
            if key == "q":
                return Action.QUIT
            if key == "d":
                return Action.DISCARD

    def request(self, prompt: Prompt, live: Callable[[], RobotState]) -> Action:
        """Show the expected keypose and wait for a key while the status line follows the robot."""
        k = prompt.keypose
        grip = "open" if prompt.gripper_open else "closed"
        done = ", ".join(prompt.recorded) or "-"
        self._write(
            f"\n[{prompt.step + 1}/{prompt.total}] next keypose: {k.name.upper()}  ({k.prompt}; "
            f"gripper {grip})\n"
            f"  recorded: {done}\n  [Enter] record  [r] redo last  [d] discard episode  [q] quit\n"
        )
        while True:
            action = self._ask(live)
            if action is Action.DISCARD:
                self._write("  discard this episode? [y/N] ")
                if self._read_key(None) != "y":
                    continue
            if action is Action.REDO and not prompt.recorded:
                self._write("  nothing recorded yet in this episode\n")
                continue
            return action

    def confirm(self, prompt: Prompt, warnings: Sequence[str]) -> bool:
        """Show the warnings; [k] keeps the keypose, anything else redoes it."""
        for w in warnings:
            self._write(f"  WARNING ({prompt.keypose.name}): {w}\n")
        self._write("  [k] keep anyway   [Enter/r] redo this keypose\n")
        return self._read_key(None) == "k"

    def end_episode(self, episode: int, written: bool) -> None:
        """Report the outcome."""
        self._write(f"=== episode {episode}: {'written' if written else 'not written'}\n")
