"""Helpers every test tree shares: a free loopback port, a bounded wait for a condition, a subprocess whose
output lines are collected and waited on."""

from __future__ import annotations

import subprocess
import threading
import time
from collections.abc import Callable
from typing import TypeVar

from launcher.ports import free_port

T = TypeVar("T")

__all__ = ["free_port", "start_logged", "wait_for", "wait_line"]


def wait_for(cond: Callable[[], T], timeout_s: float = 10.0, every_s: float = 0.01) -> T:
    """Poll ``cond`` every ``every_s`` until it returns something true or ``timeout_s`` passes; returns its
    last value (so ``assert wait_for(...)`` fails on a timeout, and a found item comes back)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got = cond()
        if got:
            return got
        time.sleep(every_s)
    return cond()


def start_logged(argv: list[str], stderr: int = subprocess.STDOUT) -> tuple[subprocess.Popen, list[str]]:
    """Start ``argv`` with its stdout collected line by line in the background (a full pipe never blocks it)."""
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=stderr, text=True, stdin=subprocess.DEVNULL)
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(iter(proc.stdout.readline, "")), daemon=True).start()
    return proc, lines


def wait_line(proc: subprocess.Popen, lines: list[str], needle: str, timeout_s: float = 30.0) -> str:
    """The first collected line holding ``needle``; fails with the output so far if the process exits first or
    ``timeout_s`` passes."""

    def found() -> str | None:
        return next((ln for ln in lines if needle in ln), None)

    wait_for(lambda: found() or proc.poll() is not None, timeout_s, every_s=0.05)
    line = found()
    if line is None and proc.poll() is not None:
        time.sleep(0.2)  # the reader thread may still hold the exited process's last lines
        line = found()
    assert line is not None, f"no {needle!r} (exit {proc.poll()}):\n{''.join(lines[-30:])}"
    return line
