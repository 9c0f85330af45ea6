"""Shared-memory interfaces between the simulator and the capture agent on one host.

The simulator exposes its "screen" the way a game window is exposed to screen capture, and reads
a virtual joystick the way the game reads a controller. Both are seqlocked shared-memory blocks,
so a reader never sees a half-written frame and a writer never waits for a reader.

Timestamps are ``time.monotonic_ns()``, which on one host is the same clock in every process.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing import resource_tracker, shared_memory
from typing import TypeVar

import numpy as np

T = TypeVar("T")

_SCREEN_MAGIC = 0x44525343  # "DRSC"
_JOY_MAGIC = 0x44524A59  # "DRJY"
_SCREEN_HEADER = np.dtype(
    [
        ("magic", "<u4"),
        ("width", "<u4"),
        ("height", "<u4"),
        ("channels", "<u4"),
        ("seq", "<u8"),
        ("frame_counter", "<u8"),
        ("timestamp_ns", "<u8"),
        ("sim_time", "<f8"),
    ]
)
_JOY_LAYOUT = np.dtype(
    [
        ("magic", "<u4"),
        ("pad", "<u4"),
        ("seq", "<u8"),
        ("sequence", "<u8"),
        ("write_time_ns", "<u8"),
        ("steer", "<f8"),
        ("throttle", "<f8"),
        ("brake", "<f8"),
    ]
)


def screen_name(instance: str) -> str:
    return f"deepracing-screen-{instance}"


def joystick_name(instance: str) -> str:
    return f"deepracing-joystick-{instance}"


_CREATED_HERE: set[str] = set()


def _open(name: str, size: int, create: bool) -> shared_memory.SharedMemory:
    if create:
        _CREATED_HERE.add(name)
        try:
            old = shared_memory.SharedMemory(name=name)
            old.close()
            old.unlink()
        except FileNotFoundError:
            pass
        return shared_memory.SharedMemory(name=name, create=True, size=size)
    try:
        shm = shared_memory.SharedMemory(name=name)
    except FileNotFoundError as exc:
        raise FileNotFoundError(f"no shared memory {name!r}: is the simulator running?") from exc
    # A reader must not unlink the writer's block when it exits (Python < 3.13 has no track=False);
    # a block this process created stays registered so that its creator's unlink is tracked.
    if name not in _CREATED_HERE:
        resource_tracker.unregister(shm._name, "shared_memory")  # type: ignore[attr-defined]
    return shm


@dataclass(frozen=True, slots=True)
class ScreenFrame:
    image: np.ndarray  # (H, W, C) uint8, RGB, a private copy
    frame_counter: int
    timestamp_ns: int
    sim_time: float


class ScreenBuffer:
    """The simulator's screen: one writer (simulator), any number of readers (capture agents)."""

    def __init__(self, instance: str, width: int = 0, height: int = 0, channels: int = 3, create: bool = False):
        if create:
            size = _SCREEN_HEADER.itemsize + width * height * channels
            self._shm = _open(screen_name(instance), size, True)
            self._header = np.ndarray((), _SCREEN_HEADER, self._shm.buf, 0)
            self._header["width"], self._header["height"], self._header["channels"] = width, height, channels
            self._header["seq"] = 0
            self._header["magic"] = _SCREEN_MAGIC
        else:
            self._shm = _open(screen_name(instance), 0, False)
            try:
                self._header = np.ndarray((), _SCREEN_HEADER, self._shm.buf, 0)
                if int(self._header["magic"]) != _SCREEN_MAGIC:
                    raise ValueError(f"shared memory {screen_name(instance)!r} is not a DeepRacing screen")
            except (TypeError, ValueError) as exc:  # too small or no magic yet: a simulator still creating it
                self._header = None  # type: ignore[assignment]
                self._shm.close()
                raise ValueError(f"shared memory {screen_name(instance)!r} is not a DeepRacing screen (yet)") from exc
        self._owner = create
        self.torn_reads = 0
        self.width, self.height = int(self._header["width"]), int(self._header["height"])
        self.channels = int(self._header["channels"])
        self._pixels = np.ndarray(
            (self.height, self.width, self.channels), np.uint8, self._shm.buf, _SCREEN_HEADER.itemsize
        )

    def write(self, image: np.ndarray, sim_time: float, timestamp_ns: int | None = None) -> int:
        """Publish a new frame (RGB uint8, the buffer's shape); returns its frame counter."""
        h = self._header
        seq = int(h["seq"])
        h["seq"] = seq + 1  # odd: write in progress
        self._pixels[...] = image
        counter = int(h["frame_counter"]) + 1
        h["frame_counter"] = counter
        h["timestamp_ns"] = time.monotonic_ns() if timestamp_ns is None else timestamp_ns
        h["sim_time"] = sim_time
        h["seq"] = seq + 2
        return counter

    @property
    def frame_counter(self) -> int:
        return int(self._header["frame_counter"])

    def read(self, out: np.ndarray | None = None, timeout_s: float = 0.5) -> ScreenFrame | None:
        """A consistent copy of the latest frame, or None before the first frame."""
        h = self._header
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            s0 = int(h["seq"])
            if s0 & 1:
                time.sleep(0)  # let the writer finish
                continue
            counter = int(h["frame_counter"])
            if counter == 0:
                return None
            ts, st = int(h["timestamp_ns"]), float(h["sim_time"])
            if out is None:
                out = np.empty_like(self._pixels)
            np.copyto(out, self._pixels)
            if int(h["seq"]) == s0:
                return ScreenFrame(out, counter, ts, st)
            time.sleep(0)
        raise TimeoutError("screen buffer kept changing while being read")

    def read_with(self, process: Callable[[np.ndarray], T], timeout_s: float = 0.5) -> tuple[T, int, int, float] | None:
        """Run ``process`` on the live pixels (no copy) and return (its result, frame counter,
        timestamp_ns, sim_time), retrying if the writer touched the frame meanwhile; None before
        the first frame. ``process`` must copy what it keeps (e.g. resize into its own array)."""
        h = self._header
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            s0 = int(h["seq"])
            if s0 & 1:
                time.sleep(0)
                continue
            counter = int(h["frame_counter"])
            if counter == 0:
                return None
            ts, st = int(h["timestamp_ns"]), float(h["sim_time"])
            result = process(self._pixels)
            if int(h["seq"]) == s0:
                return result, counter, ts, st
            self.torn_reads += 1
        raise TimeoutError("screen buffer kept changing while being read")

    def close(self) -> None:
        self._header = None  # type: ignore[assignment]
        self._pixels = None  # type: ignore[assignment]
        self._shm.close()
        if self._owner:
            with contextlib.suppress(FileNotFoundError):
                self._shm.unlink()

    def __enter__(self) -> ScreenBuffer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass(frozen=True, slots=True)
class JoystickState:
    steer: float  # -1..1, +1 = full left
    throttle: float  # 0..1
    brake: float  # 0..1
    sequence: int
    write_time_ns: int


class VirtualJoystick:
    """The simulator's controller port: the simulator creates it, a joystick backend writes it."""

    def __init__(self, instance: str, create: bool = False):
        self._shm = _open(joystick_name(instance), _JOY_LAYOUT.itemsize, create)
        self._s = np.ndarray((), _JOY_LAYOUT, self._shm.buf, 0)
        if create:
            self._s["seq"] = 0
            self._s["magic"] = _JOY_MAGIC
        elif int(self._s["magic"]) != _JOY_MAGIC:
            raise ValueError(f"shared memory {joystick_name(instance)!r} is not a DeepRacing joystick")
        self._owner = create

    def write(self, steer: float, throttle: float, brake: float, sequence: int | None = None) -> None:
        s = self._s
        seq = int(s["seq"])
        s["seq"] = seq + 1
        s["steer"] = min(1.0, max(-1.0, float(steer)))
        s["throttle"] = min(1.0, max(0.0, float(throttle)))
        s["brake"] = min(1.0, max(0.0, float(brake)))
        s["sequence"] = int(s["sequence"]) + 1 if sequence is None else sequence
        s["write_time_ns"] = time.monotonic_ns()
        s["seq"] = seq + 2

    def read(self, timeout_s: float = 0.5) -> JoystickState:
        s = self._s
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            s0 = int(s["seq"])
            if s0 & 1:
                time.sleep(0)
                continue
            state = JoystickState(
                float(s["steer"]), float(s["throttle"]), float(s["brake"]), int(s["sequence"]), int(s["write_time_ns"])
            )
            if int(s["seq"]) == s0:
                return state
        raise TimeoutError("joystick kept changing while being read")

    def close(self) -> None:
        self._s = None  # type: ignore[assignment]
        self._shm.close()
        if self._owner:
            with contextlib.suppress(FileNotFoundError):
                self._shm.unlink()

    def __enter__(self) -> VirtualJoystick:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
