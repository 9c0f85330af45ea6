"""Helpers every test tree shares: a free loopback port and a bounded wait for a condition."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TypeVar

from launcher.ports import free_port

T = TypeVar("T")

__all__ = ["free_port", "wait_for"]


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
