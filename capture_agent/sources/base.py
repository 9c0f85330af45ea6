"""What every frame source gives the agent: small RGB frames stamped with the agent clock."""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from capture_agent.resize import FrameProcessor
from protocol.clock_now import now_ns


@dataclass(slots=True)
class CapturedFrame:
    image: np.ndarray  # target-size RGB uint8: ``out`` if the caller gave one, else a fresh array
    capture_time_ns: int  # agent monotonic clock when the grab started
    source_index: int  # the source's own frame number (sim frame counter, video frame, file index)
    source_time: float | None = None  # the game session time if the source knows it (the sim: its sim time)


class FrameSource(ABC):
    """A source of frames; ``read`` blocks until the next frame is due, or returns None on timeout."""

    name = "source"

    def __init__(self, processor: FrameProcessor, rate_hz: float | None = None):
        self.processor = processor
        self.rate_hz = rate_hz
        self.skipped = 0  # frames the source produced that we never grabbed
        self.eof = False  # finite sources (video, folder) set this when done
        self._next_due = 0

    def _due(self, now_ns: int) -> bool:
        """Rate limiting: at most ``rate_hz`` frames per second (None: every frame)."""
        if not self.rate_hz:
            return True
        if now_ns < self._next_due:
            return False
        period = int(1e9 / self.rate_hz)
        # keep the phase, but never build up a backlog after a stall
        self._next_due = max(self._next_due + period, now_ns + period // 2)
        return True

    def _wait_due(self, timeout_s: float) -> bool:
        """Sleep until the next frame is due; False if ``timeout_s`` passes first."""
        deadline = now_ns() + int(timeout_s * 1e9)
        while not self._due(now_ns()):
            if now_ns() >= deadline:
                return False
            self._sleep_until(min(deadline, self._next_due))
        return True

    def _sleep_until(self, deadline_ns: int) -> None:
        left = deadline_ns - now_ns()
        if left > 0:
            time.sleep(left / 1e9)

    @abstractmethod
    def read(self, timeout_s: float = 1.0, out: np.ndarray | None = None) -> CapturedFrame | None:
        """The next frame (written into ``out`` when given, e.g. a ring-buffer slot), None on timeout."""

    def describe(self) -> str:
        return f"{self.name} ({self.processor.describe()})"

    def close(self) -> None:  # noqa: B027 - optional for sources without resources
        pass

    def __enter__(self) -> FrameSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
