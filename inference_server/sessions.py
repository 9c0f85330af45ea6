"""Per-car sessions: a ring of the last C normalised frames and their cached encoder features.

A new frame costs one image through the 2D CNN (its features are cached here); the 3D-conv branch
still needs the raw window, so the normalised frames stay in the ring too. The window resets when
the frame ids jump (a gap bigger than ``max_frame_gap``, or going backwards = a new agent session)
or the capture clock jumps, so a window never mixes frames from two moments.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import torch

from protocol.messages import FrameMeta


@dataclass
class CarSession:
    car_id: str
    context: int
    frames: torch.Tensor | None = None  # (C, 3, H, W) ring
    features: torch.Tensor | None = None  # (C, F) ring
    count: int = 0  # frames in the window (≤ C)
    head: int = 0  # next slot to write
    last_meta: FrameMeta | None = None
    last_receive_ns: int = 0
    last_seen: float = field(default_factory=time.monotonic)
    fresh: bool = False  # a frame arrived since the last prediction
    resets: int = 0
    frames_in: int = 0

    def _should_reset(self, meta: FrameMeta, max_frame_gap: int, max_time_gap_ns: int) -> bool:
        last = self.last_meta
        if last is None or self.count == 0:
            return False
        gap = meta.frame_id - last.frame_id
        return gap <= 0 or gap > max_frame_gap or meta.capture_time_ns - last.capture_time_ns > max_time_gap_ns

    def push(
        self,
        meta: FrameMeta,
        frame: torch.Tensor,
        feature: torch.Tensor,
        receive_ns: int,
        max_frame_gap: int = 1,
        max_time_gap_ns: int = 500_000_000,
    ) -> bool:
        """Insert one frame (normalised (3, H, W)) and its feature vector; returns True if the window was reset."""
        reset = self._should_reset(meta, max_frame_gap, max_time_gap_ns)
        if reset:
            self.count, self.head = 0, 0
            self.resets += 1
        if self.frames is None or self.frames.shape[1:] != frame.shape or self.frames.device != frame.device:
            self.frames = frame.new_empty((self.context, *frame.shape))
            self.count, self.head = 0, 0
        if self.features is None or self.features.shape[1:] != feature.shape:
            self.features = torch.empty((self.context, *feature.shape), dtype=torch.float32, device=feature.device)
        self.frames[self.head].copy_(frame)
        self.features[self.head].copy_(feature)
        self.head = (self.head + 1) % self.context
        self.count = min(self.count + 1, self.context)
        self.last_meta, self.last_receive_ns = meta, receive_ns
        self.last_seen = time.monotonic()
        self.fresh = True
        self.frames_in += 1
        return reset

    @property
    def ready(self) -> bool:
        return self.fresh and self.count == self.context

    def window(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(C, F) features and (C, 3, H, W) frames, oldest first."""
        assert self.frames is not None and self.features is not None
        if self.head == 0:
            return self.features, self.frames
        order = torch.arange(self.head, self.head + self.context, device=self.frames.device) % self.context
        return self.features.index_select(0, order), self.frames.index_select(0, order)


class SessionTable:
    """All cars' sessions; idle ones expire so a vanished car frees its memory."""

    def __init__(self, context: int, idle_timeout_s: float):
        self.context = context
        self.idle_timeout_s = idle_timeout_s
        self.sessions: dict[str, CarSession] = {}
        self.expired = 0

    def get(self, car: str) -> CarSession:
        s = self.sessions.get(car)
        if s is None:
            s = self.sessions[car] = CarSession(car, self.context)
        return s

    def expire(self, now: float | None = None) -> list[str]:
        now = time.monotonic() if now is None else now
        gone = [c for c, s in self.sessions.items() if now - s.last_seen > self.idle_timeout_s]
        for c in gone:
            del self.sessions[c]
        self.expired += len(gone)
        return gone

    def __len__(self) -> int:
        return len(self.sessions)
