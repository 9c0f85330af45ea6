"""The paper's circular image buffer: the latest frames in preallocated numpy memory.

Two ways in:

* zero-copy — ``reserve()`` hands out the next slot (never visible to readers), the source's
  resize writes the frame straight into it, ``commit(...)`` publishes it. This is what the agent
  does; copying a 40 KB frame into a cache-cold slot right after a 2.7 MB resize costs ≈ 12–30 µs
  on a busy machine, the commit does not.
* ``insert(image, ...)`` copies one frame in (≈ 2–5 µs with a warm cache; the paper's buffer
  took 707 µs).

The commit is one tuple stored in a list and one counter bump, nothing else: no lock, no numpy.
It runs right after the resize has streamed ≈ 4 MB through the caches, so every object it touches
is a cache miss. Measured inside the agent, the earlier commit (a structured numpy record plus a
lock) took p50 11 µs / p99 18–21 µs with CPU time equal to wall time and no context switch or GIL
wait: the cost was the cold code path itself, which is why it is now as short as it can be.

Readers use a sequence check instead of a lock (one producer): ``snapshot`` reads the frame
count, copies the span, and keeps the copy only if the count did not move far enough meanwhile
for the writer to reach a slot of the span — it fills the next slot only after bumping the count.
There is one slot more than the capacity, so the slot being written is never part of a snapshot.

``snapshot(C)`` returns copies of the last C committed frames in capture order, contiguous (no
frame of the span missing), or None until C frames have arrived. One producer, any readers.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

_NAN = float("nan")
SNAPSHOT_TIMEOUT_S = 1.0


@dataclass(frozen=True, slots=True)
class Snapshot:
    images: np.ndarray  # (C, H, W, ch) uint8, oldest first
    frame_ids: np.ndarray  # (C,) int64
    capture_time_ns: np.ndarray  # (C,) int64
    session_time: np.ndarray  # (C,) float64, NaN where unknown


class FrameRing:
    """Thread-safe ring of the latest ``capacity`` frames of one fixed shape (one producer)."""

    __slots__ = ("_images", "_meta", "_slots", "_total", "capacity", "retries", "shape")

    def __init__(self, capacity: int, shape: tuple[int, ...], dtype: np.dtype | type = np.uint8):
        if capacity < 1:
            raise ValueError("ring capacity must be ≥ 1")
        self.capacity, self.shape = capacity, tuple(shape)
        self._slots = capacity + 1  # the extra one is the slot being written
        self._images = np.zeros((self._slots, *shape), dtype)
        # (frame id, capture time ns, session time or NaN) per slot
        self._meta: list[tuple[int, int, float]] = [(-1, 0, _NAN)] * self._slots
        self._total = 0  # frames committed so far; the writer fills slot _total % _slots
        self.retries = 0  # snapshots copied again because the writer committed meanwhile

    def reserve(self) -> np.ndarray:
        """The next slot's image, to be filled in place and then ``commit``-ted (single producer)."""
        return self._images[self._total % self._slots]

    def commit(self, frame_id: int, capture_time_ns: int, session_time: float | None = None) -> int:
        """Publish the reserved slot as the newest frame; returns its slot.

        The slot's metadata is stored before the count moves: readers only look at committed slots.
        """
        total = self._total
        slot = total % self._slots
        self._meta[slot] = (frame_id, capture_time_ns, _NAN if session_time is None else session_time)
        self._total = total + 1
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
        deadline = time.monotonic() + SNAPSHOT_TIMEOUT_S
        while True:
            total = self._total
            if total < c:
                return None
            order = [(total - c + i) % self._slots for i in range(c)]
            images = self._images[order]  # a copy
            meta = [self._meta[i] for i in order]
            # the writer fills slot (total + j) % slots while the count is total + j: none of the
            # span's slots as long as j ≤ capacity - c
            if self._total - total <= self.capacity - c:
                ids, times, session = zip(*meta, strict=True)
                return Snapshot(
                    images, np.array(ids, np.int64), np.array(times, np.int64), np.array(session, np.float64)
                )
            self.retries += 1
            if time.monotonic() >= deadline:
                raise TimeoutError("the ring kept changing while a snapshot was being copied")

    def latest(self) -> tuple[np.ndarray, int, int] | None:
        """(copy of the newest image, frame id, capture time) or None when empty."""
        while True:
            total = self._total
            if total == 0:
                return None
            slot = (total - 1) % self._slots
            image = self._images[slot].copy()
            frame_id, t, _ = self._meta[slot]
            if self._total - total < self._slots - 1:  # that slot was not reserved again meanwhile
                return image, frame_id, t
            self.retries += 1
