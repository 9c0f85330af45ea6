"""The agent's Zenoh side: frames, telemetry and raw datagrams out, commands in, a liveliness token.

A client of a router (the game host on its own machine) opens a fresh session when its link dies and
declares all of it again there (``protocol.session_renewal``: Zenoh's own reconnect joins the
router's dying session, and driving came back only ≈ 1 s after the network did).

Frames go out with congestion control DROP and ``express`` (no batching): a slow or absent
consumer makes Zenoh drop a frame instead of blocking the capture loop. Telemetry and raw
datagrams use DROP too — the recording, not the network, is the lossless copy.
"""

from __future__ import annotations

import contextlib
import struct
import threading
from collections.abc import Callable

from protocol import keys
from protocol.clock_now import now_ns
from protocol.messages import Command, Telemetry
from protocol.session_renewal import SessionRenewal, fresh_session_opener
from protocol.zenoh_config import ZenohSettings

_TS = struct.Struct("<Q")


class AgentPublisher:
    """Open a Zenoh session for one car and declare everything the agent publishes."""

    def __init__(self, settings: ZenohSettings, car: str = "0", session=None):
        import zenoh

        self._zenoh = zenoh
        self.car = keys.check_car_id(car)
        self._own_session = session is None
        try:
            self.session = session or zenoh.open(zenoh.Config.from_json5(settings.to_json5()))
        except zenoh.ZError as exc:
            from protocol.errors import UsageError

            raise UsageError(
                f"cannot open the Zenoh session ({settings.mode}, connect={settings.connect}): {exc}"
            ) from None
        self._handlers: list[Callable] = []  # command handlers, declared again on a renewed session
        self._subs: list = []
        self._lock = threading.Lock()  # a renewal swaps the publishers under the capture threads
        self._declare(self.session)
        self.frames = self.telemetry_count = self.raw_count = 0
        self.errors = 0
        self.renewal: SessionRenewal | None = None
        reopen = fresh_session_opener(settings) if self._own_session else None
        if reopen is not None:
            self.renewal = SessionRenewal(self.session, reopen, self._renewed)
            self.renewal.start()

    def _declare(self, session) -> None:
        zenoh, car = self._zenoh, self.car
        fast = {"congestion_control": zenoh.CongestionControl.DROP, "express": True}
        frame = session.declare_publisher(keys.frame(car), priority=zenoh.Priority.INTERACTIVE_HIGH, **fast)
        tel = session.declare_publisher(keys.telemetry(car), priority=zenoh.Priority.INTERACTIVE_HIGH, **fast)
        raw = session.declare_publisher(keys.telemetry_raw(car), priority=zenoh.Priority.DATA, **fast)
        token = session.liveliness().declare_token(keys.alive("agent", car))
        subs = [session.declare_subscriber(keys.command(car), h) for h in self._handlers]
        with self._lock:
            self.session, self._frame, self._tel, self._raw, self._token = session, frame, tel, raw, token
            self._subs = subs

    def _renewed(self, session) -> None:
        """Declare everything on the fresh session, then undeclare the old entities (no put is using them)."""
        with self._lock:
            old = [self._token, self._frame, self._tel, self._raw, *self._subs]
        self._declare(session)
        for ent in old:
            with contextlib.suppress(Exception):
                ent.undeclare()

    def frame_payload(self, payload: bytes) -> None:
        """Put a frame already encoded (``protocol.frame_codec``: ``encode_frame`` or a ``FramePacker``)."""
        with self._lock:
            self._frame.put(payload)
        self.frames += 1

    def telemetry(self, t: Telemetry) -> None:
        """The player car on keys.telemetry(car); other cars (``<car>-<index>``) on their own keys."""
        with self._lock:
            if t.car_id == self.car:
                self._tel.put(t.to_bytes())
            else:
                self.session.put(
                    keys.telemetry(t.car_id), t.to_bytes(), congestion_control=self._zenoh.CongestionControl.DROP
                )
        self.telemetry_count += 1

    def raw(self, receive_time_ns: int, payload: bytes) -> None:
        with self._lock:
            self._raw.put(_TS.pack(receive_time_ns) + payload)
        self.raw_count += 1

    def frame_subscribers(self) -> bool:
        """Whether anyone listens to this car's frames (publisher matching status)."""
        return bool(self._frame.matching_status.matching)

    def on_command(
        self, callback: Callable[[Command, int], None], on_error: Callable[[str], None] | None = None
    ) -> None:
        """Call ``callback(command, receive_time_ns)`` for each Command on keys.command(car)."""

        def _handle(sample) -> None:
            t = now_ns()
            try:
                cmd = Command.from_bytes(sample.payload.to_bytes())
            except ValueError as exc:
                self.errors += 1
                if on_error is not None:
                    on_error(f"bad command on {sample.key_expr}: {exc}")
                return
            callback(cmd, t)

        sub = self.session.declare_subscriber(keys.command(self.car), _handle)
        with self._lock:
            self._handlers.append(_handle)
            self._subs.append(sub)

    def close(self) -> None:
        if self.renewal is not None:
            self.renewal.stop()
        for ent in (*self._subs, self._token, self._frame, self._tel, self._raw):
            with contextlib.suppress(Exception):  # already closed with the session
                ent.undeclare()
        self._subs.clear()
        if self._own_session:
            self.session.close()
