"""The paper's circular image buffer: the latest frames in preallocated numpy memory.

``insert`` copies one small frame into the next slot under a lock (≈ 2–5 µs for 66×200×3; the
paper's buffer took 707 µs); ``snapshot(C)`` returns copies of the last C frames in capture
order, contiguous (no frame of the span missing), or None until C frames have arrived.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class Snapshot:
    images: np.ndarray  # (C, H, W, ch) uint8, oldest first
    frame_ids: np.ndarray  # (C,) int64
    capture_time_ns: np.ndarray  # (C,) int64
    session_time: np.ndarray  # (C,) float64, NaN where unknown


class FrameRing:
    """Thread-safe ring of the latest ``capacity`` frames of one fixed shape."""

    def __init__(self, capacity: int, shape: tuple[int, ...], dtype: np.dtype | type = np.uint8):
        if capacity < 1:
            raise ValueError("ring capacity must be ≥ 1")
        self.capacity, self.shape = capacity, tuple(shape)
        self._images = np.zeros((capacity, *shape), dtype)
        self._ids = np.full(capacity, -1, np.int64)
        self._times = np.zeros(capacity, np.int64)
        self._session = np.full(capacity, np.nan, np.float64)
        self._lock = threading.Lock()
        self._total = 0  # frames inserted so far

    def insert(self, image: np.ndarray, frame_id: int, capture_time_ns: int, session_time: float | None = None) -> int:
        """Copy one frame in; returns its slot."""
        with self._lock:
            slot = self._total % self.capacity
            np.copyto(self._images[slot], image)
            self._ids[slot] = frame_id
            self._times[slot] = capture_time_ns
            self._session[slot] = np.nan if session_time is None else session_time
            self._total += 1
        return slot

    def __len__(self) -> int:
        return min(self._total, self.capacity)

    @property
    def total(self) -> int:
        return self._total

    def snapshot(self, count: int | None = None) -> Snapshot | None:
        """Copies of the last ``count`` frames (default: capacity), oldest first; None if fewer arrived.

        Frames are contiguous by insertion; ``frame_ids`` lets a caller check the source skipped none.
        """
        c = self.capacity if count is None else count
        if not 1 <= c <= self.capacity:
            raise ValueError(f"snapshot of {c} frames from a ring of {self.capacity}")
        with self._lock:
            if self._total < c:
                return None
            end = self._total % self.capacity
            idx = (np.arange(end - c, end)) % self.capacity
            return Snapshot(self._images[idx], self._ids[idx], self._times[idx], self._session[idx])

    def latest(self) -> tuple[np.ndarray, int, int] | None:
        """(copy of the newest image, frame id, capture time) or None when empty."""
        with self._lock:
            if self._total == 0:
                return None
            slot = (self._total - 1) % self.capacity
            return self._images[slot].copy(), int(self._ids[slot]), int(self._times[slot])
