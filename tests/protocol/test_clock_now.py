"""protocol.clock_now: the game path's stamping clock (fine-grained on Windows < 3.13 too)."""

from __future__ import annotations

import time

import numpy as np

from protocol import clock_now
from protocol.clock_now import AnchoredClock, now_ns


def _resolution_ns(clock, n: int = 20_000) -> int:
    """The smallest nonzero step between successive reads (bounded: ``n`` reads)."""
    reads = np.array([clock() for _ in range(n)], dtype=np.int64)
    steps = np.diff(reads)
    assert (steps >= 0).all(), "went backwards"
    return int(steps[steps > 0].min())


def test_now_ns_is_monotonic_fine_and_the_monotonic_clock_here():
    assert _resolution_ns(now_ns) < 1_000_000  # sub-millisecond
    if not clock_now.COARSE_MONOTONIC:
        assert now_ns is time.monotonic_ns  # the clock every other process on this host reads


def test_anchored_clock_on_a_coarse_reference_is_fine_and_on_its_epoch():
    """The Windows < 3.13 path, exercised here with a 15.6 ms-step monotonic clock as reference."""
    tick = 15_625_000

    def coarse() -> int:
        return time.monotonic_ns() // tick * tick

    clk = AnchoredClock(coarse)
    assert _resolution_ns(clk.now_ns) < 1_000_000

    # anchored at a tick edge: on the true monotonic clock to within the edge's bracket, not a tick off.
    # Each comparison is bracketed by two monotonic reads and the narrowest of 20 kept, so a preemption
    # between the reads (2.4 ms once, beside a CI run and a training run) does not count as clock error.
    def error_ns() -> tuple[int, int]:
        m0 = time.monotonic_ns()
        a = clk.now_ns()
        m1 = time.monotonic_ns()
        return m1 - m0, a - (m0 + m1) // 2

    width, err = min(error_ns() for _ in range(20))
    assert abs(err) < 1_000_000 + clk.bracket_ns + width, (err, width, clk.bracket_ns)
    for _ in range(5):  # never ahead of the coarse clock by a whole tick, or behind it
        d = clk.now_ns() - coarse()
        assert -2_000_000 < d < tick + 2_000_000
        time.sleep(0.01)


def test_anchoring_keeps_the_narrowest_bracket():
    """A reference that stalls (a preemption while anchoring) widens a bracket; a later narrow one is kept."""
    calls = {"n": 0}

    def stalling() -> int:  # ticks every read; the first try's tick read takes 5 ms, as if preempted
        calls["n"] += 1
        if calls["n"] == 2:
            time.sleep(0.005)
        return time.monotonic_ns()

    clk = AnchoredClock(stalling, good_ns=1_000_000)
    assert clk.bracket_ns < 1_000_000 and calls["n"] > 2  # retried, and kept the narrow one
    m0 = time.monotonic_ns()
    a = clk.now_ns()
    m1 = time.monotonic_ns()
    assert m0 - 1_000_000 <= a <= m1 + 1_000_000


def test_now_ns_runs_at_the_wall_clocks_rate():
    """Over a short run it advances as time.time_ns does (NTP slews are ppm, so a bound of 2 ms)."""
    clk = AnchoredClock()
    m0, a0, w0 = now_ns(), clk.now_ns(), time.time_ns()
    time.sleep(0.5)
    m1, a1, w1 = now_ns(), clk.now_ns(), time.time_ns()
    assert abs((m1 - m0) - (w1 - w0)) < 2_000_000
    assert abs((a1 - a0) - (w1 - w0)) < 2_000_000
