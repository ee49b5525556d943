"""Logging set-up for the command line. Library modules only call ``logging.getLogger(__name__)``."""

from __future__ import annotations

import logging
import sys

_FORMAT = "%(asctime)s %(levelname)-7s %(name)s: %(message)s"


def setup_logging(verbosity: int = 0, *, quiet: bool = False) -> None:
    """Configure the root logger once for a command-line run.

    Args:
        verbosity: 0 → INFO, 1 or more → DEBUG.
        quiet: only warnings and errors.
    """
    level = logging.WARNING if quiet else (logging.DEBUG if verbosity > 0 else logging.INFO)
    root = logging.getLogger()
    if not any(getattr(h, "_metadp", False) for h in root.handlers):
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter(_FORMAT, datefmt="%H:%M:%S"))
        handler._metadp = True  # type: ignore[attr-defined]
        root.addHandler(handler)
    root.setLevel(level)
