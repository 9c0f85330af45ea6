"""Stopping the server always finishes: a shutdown step that fails or hangs is logged, not fatal."""

from __future__ import annotations

import logging
import threading
import time

from inference_server.service import _bounded


def test_a_hanging_step_is_logged_with_the_stacks_and_left_behind(caplog, capfd) -> None:
    release = threading.Event()
    caplog.set_level(logging.ERROR, logger="deepracing.server")
    t0 = time.monotonic()
    _bounded("stuck step", lambda: release.wait(30), timeout_s=0.3)
    took = time.monotonic() - t0
    release.set()
    assert 0.3 <= took < 2.0
    assert "stuck step did not finish" in caplog.text
    err = capfd.readouterr().err  # every thread's stack, the stuck one's ending in this file
    assert "most recent call first" in err and "test_service_stop.py" in err


def test_a_failing_step_is_logged_and_the_next_one_runs(caplog) -> None:
    caplog.set_level(logging.ERROR, logger="deepracing.server")
    ran = []

    def boom() -> None:
        raise RuntimeError("session already closed")

    _bounded("broken step", boom, timeout_s=2.0)
    _bounded("next step", lambda: ran.append(True), timeout_s=2.0)
    assert "broken step failed" in caplog.text and "session already closed" in caplog.text
    assert ran == [True]
