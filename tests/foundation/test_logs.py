"""The command line's log handler follows sys.stderr (a replaced and closed stderr is never written to)."""

from __future__ import annotations

import io
import logging
import sys
import threading

import pytest

from metadp_deploy.logs import setup_logging


def test_the_log_follows_a_replaced_stderr(monkeypatch: pytest.MonkeyPatch) -> None:
    root = logging.getLogger()
    saved_handlers, saved_level = root.handlers[:], root.level
    try:
        first = io.StringIO()
        monkeypatch.setattr(sys, "stderr", first)
        setup_logging()
        logging.getLogger("metadp_deploy.test").info("to the first stderr")
        first.close()  # as a test's capture is closed when it ends
        second = io.StringIO()
        monkeypatch.setattr(sys, "stderr", second)
        errors: list[BaseException] = []

        def log_from_a_thread() -> None:
            try:
                logging.getLogger("metadp_deploy.test").info("to the second stderr")
            except BaseException as exc:  # the thread reports whatever it raised
                errors.append(exc)

        t = threading.Thread(target=log_from_a_thread)
        t.start()
        t.join()
        assert not errors
        out = second.getvalue()
        assert "to the second stderr" in out and "Logging error" not in out
    finally:
        root.handlers[:] = saved_handlers
        root.setLevel(saved_level)
