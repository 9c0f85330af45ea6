"""The simulator's screen (protocol.shm.ScreenBuffer): poll for a new frame counter, shrink in place.

The fast path resizes straight out of shared memory under the buffer's seqlock (retrying if the
simulator wrote meanwhile), which saves copying the full 1280×720 frame (≈ 0.2–0.3 ms) before
shrinking it; it falls back to ``ScreenBuffer.read`` if the buffer's layout is not the known one.
"""

from __future__ import annotations

import time

import numpy as np

from capture_agent.resize import FrameProcessor
from capture_agent.sources.base import CapturedFrame, FrameSource
from protocol.clock_now import now_ns

REATTACH_AFTER_S = 1.0


def shm_identity(name: str) -> int | None:
    """The inode of a POSIX shared-memory block (Linux: /dev/shm/NAME), or None where unknown.

    A restarted simulator unlinks and recreates its blocks under the same name; a changed inode
    tells a reader that its mapping is of the old, dead block.
    """
    import os

    try:
        return os.stat(f"/dev/shm/{name}").st_ino
    except OSError:
        return None


class SimScreenSource(FrameSource):
    name = "sim"

    def __init__(
        self,
        instance: str,
        processor: FrameProcessor,
        rate_hz: float | None = None,
        poll_s: float = 0.0005,
        open_timeout_s: float = 10.0,
    ):
        super().__init__(processor, rate_hz)
        self.instance, self.poll_s, self.open_timeout_s = instance, poll_s, open_timeout_s
        self._buf = None
        self._last_counter = 0
        self.torn_retries = 0
        self.reattached = 0
        self._identity: int | None = None
        self._not_ready: ValueError | None = None
        self._last_new = time.monotonic()

    def _open(self, deadline: float) -> bool:
        from protocol.shm import ScreenBuffer, screen_name

        while self._buf is None:
            try:
                self._identity = shm_identity(screen_name(self.instance))
                self._buf = ScreenBuffer(self.instance)
                self._last_new = time.monotonic()
            except (FileNotFoundError, ValueError) as exc:  # ValueError: a block whose header is not written yet
                self._not_ready = exc if isinstance(exc, ValueError) else None
                if time.monotonic() >= deadline:
                    return False
                time.sleep(0.05)
        return True

    def wait_open(self, timeout_s: float | None = None) -> None:
        """Block until the simulator's screen exists; FileNotFoundError naming it otherwise."""
        if not self._open(time.monotonic() + (self.open_timeout_s if timeout_s is None else timeout_s)):
            from protocol.shm import screen_name

            if self._not_ready is not None:
                raise ValueError(f"{self._not_ready}: is a simulator still starting, or another program using it?")

            raise FileNotFoundError(
                f"no simulator screen {screen_name(self.instance)!r}: is `deepracing sim --screen {self.instance}` running?"
            )

    def read(self, timeout_s: float = 1.0, out: np.ndarray | None = None) -> CapturedFrame | None:
        deadline = time.monotonic() + timeout_s
        if not self._open(deadline):
            return None
        buf = self._buf
        while True:
            counter = buf.frame_counter
            if counter != self._last_counter:
                now = now_ns()
                if self._due(now):
                    frame = self._grab(now, out)
                    if frame is not None:
                        if self._last_counter and frame.source_index > self._last_counter + 1:
                            self.skipped += frame.source_index - self._last_counter - 1
                        self._last_counter = frame.source_index
                        self._last_new = time.monotonic()
                        return frame
                else:
                    self._last_counter = counter  # rate-limited: deliberately not taken
            now_s = time.monotonic()
            if now_s - self._last_new > REATTACH_AFTER_S and self._maybe_reattach():
                buf = self._buf
                continue
            if now_s >= deadline:
                return None
            time.sleep(self.poll_s)

    def _maybe_reattach(self) -> bool:
        """No new frame for a while: if the simulator was restarted (a new block), attach to it."""
        from protocol.shm import ScreenBuffer, screen_name

        self._last_new = time.monotonic()  # check at most once per REATTACH_AFTER_S
        ident = shm_identity(screen_name(self.instance))
        if ident is None or ident == self._identity:
            return False
        try:
            new = ScreenBuffer(self.instance)
        except (FileNotFoundError, ValueError):
            return False
        self._buf.close()
        self._buf, self._identity = new, ident
        self._last_counter = 0
        self.reattached += 1
        return True

    def _grab(self, now_ns: int, out: np.ndarray | None) -> CapturedFrame | None:
        buf = self._buf
        before = buf.torn_reads
        # crop + resize straight from shared memory, no full-size copy
        shot = buf.read_with(lambda pixels: self.processor(pixels, out))
        self.torn_retries += buf.torn_reads - before
        if shot is None:
            return None
        small, counter, _, sim_time = shot
        return CapturedFrame(small, now_ns, counter, sim_time)

    def close(self) -> None:
        if self._buf is not None:
            self._buf.close()
            self._buf = None
