"""Apply commands to a backend, and fail safe when they stop coming.

The watchdog thread sleeps until exactly ``last command + timeout`` (not a polling tick), so the
deadman fires at the timeout plus scheduling noise: no command for 200 ms → steering centred,
throttle 0, brake at the configured safe value. Until the first command the output is safe too.

On close the safe output is the last thing written: the watchdog stops, commands that still arrive
(Zenoh delivers until its session closes, after the applier) are dropped, the safe output is
written, then the device is released (backends write nothing on close).

Stale commands are never applied. A command names the capture time of the frame it comes from, on
this agent's own clock (the agent stamped that frame), so its age needs no clock shared with the
controller's host: one whose frame is older than ``max_command_age_ms`` is dropped, and so is one
from an older frame than the last command applied (reordered). After a link cut, the commands
queued behind it arrived in one burst (132/s) and were applied before fresh ones; now they are
dropped, and the deadman's safe output holds until a fresh one comes.
"""

from __future__ import annotations

import threading
import time

from pydantic import BaseModel, ConfigDict, Field

from capture_agent.joystick.base import Calibration, JoystickBackend
from protocol.clock_now import now_ns
from protocol.messages import Command


class DeadmanSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")
    timeout_ms: float = Field(default=200.0, gt=0.0, description="no command for this long → safe output")
    safe_steer: float = Field(default=0.0, ge=-1.0, le=1.0)
    safe_throttle: float = Field(default=0.0, ge=0.0, le=1.0)
    safe_brake: float = Field(default=0.5, ge=0.0, le=1.0)
    repeat_ms: float = Field(default=100.0, gt=0.0, description="re-apply the safe output this often while tripped")
    max_command_age_ms: float = Field(
        default=500.0,
        ge=0.0,
        description="drop a command whose frame was captured longer ago than this (0 = never: a lockstep world, "
        "where the world waits for the model); only for frames this agent stamped",
    )


class CommandApplier:
    """Commands in (any thread), calibrated device writes out, deadman in its own thread."""

    def __init__(
        self,
        backend: JoystickBackend,
        calibration: Calibration | None = None,
        deadman: DeadmanSettings | None = None,
        own_clock: bool = True,
    ):
        """``own_clock``: commands' capture times are on this process's monotonic clock (the agent
        publishes the frames): only then can their age be judged here."""
        self.backend = backend
        self.own_clock = own_clock
        self.calibration = calibration or Calibration()
        self.deadman = deadman or DeadmanSettings()
        self.applied = 0
        self.trips = 0
        self.tripped = True
        self.last_command: Command | None = None
        self.last_command_ns = 0
        self.last_trip_ns = 0  # when the deadman last fired (monotonic ns)
        self.last_output: tuple[float, float, float] | None = None
        self.errors = 0  # failed safe writes in the watchdog (it keeps running)
        self.dropped_after_close = 0
        self.dropped_stale = 0  # frame older than max_command_age_ms
        self.dropped_reordered = 0  # frame older than the last applied command's
        self._last_capture_ns: int | None = None
        self._closed = False
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._stop = False
        self._apply_safe(new_step=False)
        self._thread = threading.Thread(target=self._watch, name="deadman", daemon=True)
        self._thread.start()

    def _apply_safe(self, new_step: bool) -> None:
        d = self.deadman
        out = (d.safe_steer, d.safe_throttle, d.safe_brake)  # safe values bypass calibration on purpose
        self.backend.apply(*out, new_step=new_step)
        self.last_output = out

    def command(self, cmd: Command, receive_time_ns: int | None = None) -> None:
        """Apply one command now and re-arm the deadman."""
        t = now_ns() if receive_time_ns is None else receive_time_ns
        out = self.calibration.apply(cmd.steer, cmd.throttle, cmd.brake)
        with self._lock:
            if self._closed:  # the safe output was the last write; nothing may follow it
                self.dropped_after_close += 1
                return
            captured = cmd.capture_time_ns if self.own_clock and not cmd.safe else None
            if captured is not None:
                max_age_ns = self.deadman.max_command_age_ms * 1e6
                if max_age_ns and t - captured > max_age_ns:
                    self.dropped_stale += 1
                    return
                if self._last_capture_ns is not None and captured < self._last_capture_ns:
                    self.dropped_reordered += 1
                    return
                self._last_capture_ns = captured
            self.backend.apply(*out, new_step=True)
            self.last_output = out
            self.last_command, self.last_command_ns = cmd, t
            self.applied += 1
            self.tripped = False
            self._wake.notify()

    def _watch(self) -> None:
        """The watchdog; a failing write (a device gone for a moment) must not end it."""
        while True:
            try:
                self._watch_loop()
                return
            except Exception:
                self.errors += 1
                time.sleep(self.deadman.repeat_ms / 1e3)

    def _watch_loop(self) -> None:
        timeout_ns = int(self.deadman.timeout_ms * 1e6)
        repeat_s = self.deadman.repeat_ms / 1e3
        with self._lock:
            while not self._stop:
                if self.tripped:
                    self._wake.wait(timeout=repeat_s)
                    if self.tripped and not self._stop:
                        self._apply_safe(new_step=False)
                    continue
                left = self.last_command_ns + timeout_ns - now_ns()
                if left > 0:
                    self._wake.wait(timeout=left / 1e9)
                    continue
                self.tripped = True  # before the write: if it fails, the retry path re-applies
                self.trips += 1
                self.last_trip_ns = now_ns()
                self._apply_safe(new_step=False)

    def close(self) -> None:
        """Leave the device in the safe state: stop the watchdog, refuse later commands, write the
        safe output, release the device. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._stop = True
            self._closed = True
            self._wake.notify()
        self._thread.join(timeout=2.0)
        try:
            with self._lock:
                self._apply_safe(new_step=False)
        finally:
            self.backend.close()
