"""The paper's circular image buffer: the latest frames in preallocated numpy memory.

Two ways in:

* zero-copy — ``reserve()`` hands out the next slot (never visible to readers), the source's
  resize writes the frame straight into it, ``commit(...)`` publishes it (≈ 1–2 µs: metadata
  under a lock). This is what the agent does; copying a 40 KB frame into a cache-cold slot right
  after a 2.7 MB resize costs ≈ 12–30 µs on a busy machine, the commit does not.
* ``insert(image, ...)`` copies one frame in (≈ 2–5 µs with a warm cache; the paper's buffer
  took 707 µs).

``snapshot(C)`` returns copies of the last C committed frames in capture order, contiguous (no
frame of the span missing), or None until C frames have arrived. There is one slot more than the
capacity, so the slot being written is never part of a snapshot. One producer, any readers.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np

_NAN = float("nan")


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
        self._slots = capacity + 1  # the extra one is the slot being written
        self._images = np.zeros((self._slots, *shape), dtype)
        # one record per slot, written with one numpy assignment (the commit is on the hot path)
        self._meta = np.zeros(self._slots, [("id", "<i8"), ("t", "<i8"), ("s", "<f8")])
        self._meta["id"] = -1
        self._meta["s"] = np.nan
        self._lock = threading.Lock()
        self._total = 0  # frames inserted so far

    def reserve(self) -> np.ndarray:
        """The next slot's image, to be filled in place and then ``commit``-ted (single producer)."""
        return self._images[self._total % self._slots]

    def commit(self, frame_id: int, capture_time_ns: int, session_time: float | None = None) -> int:
        """Publish the reserved slot as the newest frame; returns its slot.

        The slot's metadata is written before the lock: readers only look at committed slots.
        """
        slot = self._total % self._slots
        self._meta[slot] = (frame_id, capture_time_ns, _NAN if session_time is None else session_time)
        with self._lock:
            self._total += 1
        return slot

    def insert(self, image: np.ndarray, frame_id: int, capture_time_ns: int, session_time: float | None = None) -> int:
        """Copy one frame in; returns its slot."""
        np.copyto(self.reserve(), image)
        return self.commit(frame_id, capture_time_ns, session_time)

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
            end = self._total % self._slots
            idx = (np.arange(end - c, end)) % self._slots
            meta = self._meta[idx]
            return Snapshot(self._images[idx], meta["id"], meta["t"], meta["s"])

    def latest(self) -> tuple[np.ndarray, int, int] | None:
        """(copy of the newest image, frame id, capture time) or None when empty."""
        with self._lock:
            if self._total == 0:
                return None
            slot = (self._total - 1) % self._slots
            return self._images[slot].copy(), int(self._meta["id"][slot]), int(self._meta["t"][slot])
