"""Keep the capture loop from being preempted by the agent's own helper threads (Linux).

Measured inside the agent (simulator at 1280×720, 60 Hz, same two cores, per-thread getrusage
around each phase): part of the tail of capture → publish came from the capture thread losing its
CPU in the middle of the resize — involuntary context switches in 6–17 % of resizes and in 27–89 %
of the slowest 1 % of frames, wall time up to 1.3 ms above CPU time there — rather than from GIL
waits (voluntary switches in ≈ 1.5 % of resizes). The threads that wake up then are the agent's
own: the UDP receiver and telemetry pipeline (the game sends its datagrams when it shows a frame,
i.e. just when the capture starts), the recording writer and Zenoh's threads. With them batch, the
same 60 s run went from p99 2.7 to 2.1 ms and involuntary switches to 4 % of resizes.

Linux's CFS lets a waking SCHED_OTHER thread preempt the running one; a waking SCHED_BATCH thread
never does — it runs on an idle core, or when the running thread blocks or its slice ends. So
every helper thread is created SCHED_BATCH and the capture thread stays SCHED_OTHER. Batch threads
still get their full fair share of CPU time (the telemetry keeps up: 0 datagrams lost); only their
wake-up latency can grow while both cores are busy. Switching between the two policies needs no
privilege. Elsewhere (Windows, macOS) this is a no-op.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

_BATCH = getattr(os, "SCHED_BATCH", None)


def thread_policy() -> str:
    """The calling thread's scheduling policy by name (``other``, ``batch``, …; ``n/a`` off Linux)."""
    if _BATCH is None or not hasattr(os, "sched_getscheduler"):
        return "n/a"
    names = {os.SCHED_OTHER: "other", _BATCH: "batch"}
    for name in ("SCHED_IDLE", "SCHED_FIFO", "SCHED_RR"):
        if hasattr(os, name):
            names[getattr(os, name)] = name[6:].lower()
    return names.get(os.sched_getscheduler(0), "?")


@contextlib.contextmanager
def helper_threads(mode: str = "batch") -> Iterator[str]:
    """Threads started inside this block inherit SCHED_BATCH (``mode="batch"``); the calling thread
    gets its own policy back on exit. Yields what was done, for the agent's start-up line."""
    if mode != "batch" or _BATCH is None:
        yield "normal"
        return
    before = os.sched_getscheduler(0)
    if before != os.SCHED_OTHER:  # someone chose a policy for us (e.g. SCHED_FIFO): leave it alone
        yield f"normal (capture thread already {thread_policy()})"
        return
    try:
        os.sched_setscheduler(0, _BATCH, os.sched_param(0))
    except OSError as exc:
        yield f"normal ({exc.strerror})"
        return
    try:
        yield "batch"
    finally:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
