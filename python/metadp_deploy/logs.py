"""Logging set-up for the command line. Library modules only call ``logging.getLogger(__name__)``."""

from __future__ import annotations

import logging
import sys
from typing import TextIO

_FORMAT = "%(asctime)s %(levelname)-7s %(name)s: %(message)s"


class _StderrHandler(logging.StreamHandler[TextIO]):
    """A stream handler on the ``sys.stderr`` of the moment each record is emitted, not the one at set-up:
    when stderr is replaced (a caller's redirection, a test's capture that is closed afterwards), the log
    follows it instead of writing into a closed stream from whatever thread logs next."""

    @property
    def stream(self) -> TextIO:
        return sys.stderr

    @stream.setter
    def stream(self, value: TextIO) -> None:
        """StreamHandler's constructor and setStream assign it; the current stderr always wins."""


def setup_logging(verbosity: int = 0, *, quiet: bool = False) -> None:
    """Configure the root logger once for a command-line run.

    Args:
        verbosity: 0 → INFO, 1 or more → DEBUG.
        quiet: only warnings and errors.
    """
    level = logging.WARNING if quiet else (logging.DEBUG if verbosity > 0 else logging.INFO)
    root = logging.getLogger()
    if not any(getattr(h, "_metadp", False) for h in root.handlers):
        handler = _StderrHandler()
        handler.setFormatter(logging.Formatter(_FORMAT, datefmt="%H:%M:%S"))
        handler._metadp = True  # type: ignore[attr-defined]
        root.addHandler(handler)
    root.setLevel(level)
