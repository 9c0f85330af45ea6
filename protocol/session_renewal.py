"""A client's Zenoh session, replaced by a fresh one when its link to the router dies.

Why not let Zenoh reconnect on its own: when a link is cut for longer than the lease, both sides
drop it, but the router's close of the dead session waits until the network returns (its last
write on the dead socket finishes only at TCP's next retransmission). The client's first reconnect
carries the same Zenoh id, joins that dying session and is closed with it a few hundred ms later;
only the second attempt holds (0.6-1.3 s after the link returns, measured across network
namespaces). A new session has a new id: the router takes it as a stranger, whatever state the old
one is in, and traffic flows as soon as the link does.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable

from protocol.zenoh_config import ZenohSettings

log = logging.getLogger("deepracing.zenoh")

# How long one open of the fresh session waits for the router before it starts over. Within an open,
# Zenoh retries every 100-250 ms, the quickest way back; starting over costs a new runtime (one-second
# opens took up to 1.1 s to recover). Bounded so that stopping during an outage can wait for the open
# to end instead of leaving it to run into the interpreter's exit.
RENEWAL_OPEN_MS = 5000


def fresh_session_opener(zenoh_settings: ZenohSettings) -> Callable[[], object] | None:
    """How a role opens a session like its own for a renewal; None in peer mode, where there is no
    router link to renew."""
    if zenoh_settings.effective_mode != "client":
        return None
    import zenoh

    config = zenoh_settings.to_json5(RENEWAL_OPEN_MS)
    return lambda: zenoh.open(zenoh.Config.from_json5(config))


class SessionRenewal:
    """Watch ``session``'s transports to routers; once the last one closes, open a fresh session.

    ``on_renewed(new_session)`` declares everything again on the new session and returns; the old
    session is closed afterwards, here, so its late callbacks can be told apart by the caller. A
    failed open (the network still down) is retried until ``stop()``.
    """

    def __init__(
        self, session, open_session: Callable[[], object], on_renewed: Callable[[object], None], retry_s: float = 0.1
    ):
        self.session = session
        self._open, self._on_renewed, self._retry_s = open_session, on_renewed, retry_s
        self._stop = threading.Event()
        self._lost = threading.Event()
        self._routers: set[str] = set()
        self._lock = threading.Lock()
        self._listener = None
        self.renewals = 0
        self._thread = threading.Thread(target=self._run, name="deepracing-zenoh-renewal", daemon=True)

    def start(self) -> None:
        self._watch(self.session)
        self._thread.start()

    def stop(self, timeout_s: float = RENEWAL_OPEN_MS / 1e3 + 1.0) -> None:
        """Stop watching; waits for a renewal in progress (an open gives up after ``RENEWAL_OPEN_MS``)."""
        self._stop.set()
        self._lost.set()
        self._thread.join(timeout=timeout_s)

    def _watch(self, session) -> None:
        """Follow the session's transport events (its router links: opened, closed), history included."""
        import zenoh

        with self._lock:
            self._routers.clear()

        def on_event(event) -> None:
            if session is not self.session or event.transport.whatami != zenoh.WhatAmI.ROUTER:
                return  # a replaced session closing, or a peer
            with self._lock:
                if event.kind == zenoh.SampleKind.PUT:
                    self._routers.add(str(event.transport.zid))
                    return
                self._routers.discard(str(event.transport.zid))
                if not self._routers:
                    self._lost.set()

        self._listener = session.info.declare_transport_events_listener(on_event, history=True)

    def _run(self) -> None:
        while True:
            self._lost.wait()
            if self._stop.is_set():
                return
            lost_at = time.monotonic()
            log.warning("Zenoh link to the router lost; opening a fresh session")
            new = self._open_until_stopped()
            if new is None:
                return
            old, old_listener = self.session, self._listener
            self._lost.clear()
            self.session = new
            self._watch(new)
            self._on_renewed(new)
            self.renewals += 1
            log.info(
                "Zenoh session renewed %.0f ms after the loss (zid %s, was %s)",
                (time.monotonic() - lost_at) * 1e3,
                new.info.zid(),
                old.info.zid(),
            )
            with contextlib.suppress(Exception):
                old_listener.undeclare()
            with contextlib.suppress(Exception):
                old.close()

    def _open_until_stopped(self):
        while not self._stop.is_set():
            try:
                new = self._open()
            except Exception as exc:  # the network is still down: Zenoh gave up on its connect timeout
                log.debug("fresh Zenoh session not open yet: %s", exc)
                self._stop.wait(self._retry_s)
                continue
            if self._stop.is_set():
                with contextlib.suppress(Exception):
                    new.close()
                return None
            return new
        return None
