"""The one clock that stamps frames, datagrams and commands on the game path: ``now_ns()``.

Why not plain ``time.monotonic_ns()``: on Windows before Python 3.13 it is GetTickCount64, which
moves in 15.6 ms steps (CPython gh-88494; 3.13 moved it to QueryPerformanceCounter). Every frame
and datagram stamped with it would be up to a tick off, and the clock sync, the ramp test and the
labels with them. ``time.perf_counter_ns()`` is QueryPerformanceCounter there (sub-µs, one
system-wide counter, so every process reads the same one).

Why anchored to ``time.monotonic_ns()`` and not to ``time.time_ns()``: every stamp on the wire is
read against the monotonic clock of the same host by other processes (the controller's
``protocol.clock_offset`` treats a same-host offset under 20 ms as one shared clock, the
simulator's shared memory, the benchmarks' frame ages) and the wall clock can be stepped by NTP.
So on Windows < 3.13 the counter is offset once, at import, onto the monotonic clock's epoch (at a
tick edge, so within a few µs instead of 15.6 ms); everywhere else ``now_ns`` *is*
``time.monotonic_ns`` (already fine-grained: CLOCK_MONOTONIC on Linux, QPC on Windows ≥ 3.13).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable

# Windows before 3.13: time.monotonic() is GetTickCount64 (15.6 ms steps)
COARSE_MONOTONIC = sys.platform == "win32" and sys.version_info < (3, 13)


class AnchoredClock:
    """``perf_counter_ns`` shifted once onto ``reference``'s epoch, taken at one of its tick edges.

    The edge is bracketed by two fine reads (before the last read of the old tick, after the first
    read of the new one); a bracket widened by a preemption (a loaded box: milliseconds) is retried
    and the narrowest of ``tries`` kept, so the offset is good to the bracket, microseconds.
    """

    def __init__(
        self, reference: Callable[[], int] = time.monotonic_ns, max_wait_s: float = 0.05, tries: int = 5,
        good_ns: int = 100_000,
    ):  # fmt: skip
        fine = time.perf_counter_ns
        best: tuple[int, int] | None = None  # (bracket width, offset)
        for _ in range(tries):
            lo, old = fine(), reference()
            end = lo + int(max_wait_s * 1e9)
            while True:  # wait for the reference to tick (≤ one tick, bounded): the edge lies in [lo, hi]
                before = fine()
                ref = reference()
                hi = fine()
                if ref != old or hi >= end:
                    break
                lo = before
            width, offset = hi - lo, ref - (lo + hi) // 2
            if best is None or width < best[0]:
                best = (width, offset)
            if width <= good_ns:
                break
        self.offset_ns = best[1]
        self.bracket_ns = best[0]

    def now_ns(self) -> int:
        return time.perf_counter_ns() + self.offset_ns


if COARSE_MONOTONIC:  # pragma: no cover - Windows with Python < 3.13 only
    now_ns: Callable[[], int] = AnchoredClock().now_ns
else:
    now_ns = time.monotonic_ns


def clock_name() -> str:
    """What ``now_ns`` reads (for reports)."""
    return "perf_counter anchored to monotonic" if COARSE_MONOTONIC else "monotonic"
