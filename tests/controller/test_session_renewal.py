"""A controller that loses its router opens a fresh Zenoh session (a new id) and its commands flow again.

Real processes on loopback: ``deepracing router`` is killed and started again on the same port; the
controller (client mode) must renew its session and a listener on the new router must receive its
commands, with sequence numbers that go on from before the loss. (Why a fresh session, and the
recovery it buys across a cut network link: protocol/session_renewal.py and the namespace test.)
"""

from __future__ import annotations

import json
import signal
import threading

import pytest

from tests.launcher.cli_helpers import CLI
from tests.net_helpers import free_port, start_logged, wait_for, wait_line

zenoh = pytest.importorskip("zenoh")


class CommandListener:
    """A client session on the router that records every command's sequence number for car A."""

    def __init__(self, endpoint: str):
        from protocol import keys
        from protocol.zenoh_config import ZenohSettings

        self.sequences: list[int] = []
        self._lock = threading.Lock()
        cfg = ZenohSettings(mode="client", connect=[endpoint]).to_json5()
        self.session = zenoh.open(zenoh.Config.from_json5(cfg))
        self.session.declare_subscriber(keys.command("A"), self._on)

    def _on(self, sample) -> None:
        with self._lock:
            self.sequences.append(json.loads(sample.payload.to_bytes())["sequence"])

    def seen(self) -> list[int]:
        with self._lock:
            return list(self.sequences)


def _router(port: int):
    proc, lines = start_logged([*CLI, "router", "--listen", f"tcp/127.0.0.1:{port}"])
    wait_line(proc, lines, "listening on")
    return proc


def test_the_controller_renews_its_session_when_the_router_comes_back():
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    router = _router(port)
    ctl, lines = start_logged(
        [*CLI, "controller", "--car", "A", "--mode", "client", "--connect", ep, "--log-level", "INFO"]
    )
    listener = None
    try:
        wait_line(ctl, lines, "deepracing controller: car A")
        listener = CommandListener(ep)
        assert wait_for(listener.seen, 15), "no command from the controller through the router"
        router.send_signal(signal.SIGKILL)
        router.wait(10)
        listener.session.close()
        wait_line(ctl, lines, "link to the router lost", timeout_s=15)

        router = _router(port)
        renewed = wait_line(ctl, lines, "Zenoh session renewed", timeout_s=30)
        listener = CommandListener(ep)
        after = wait_for(listener.seen, 15)
        assert after, f"no command after the renewal ({renewed.strip()}):\n{''.join(lines[-20:])}"
        assert min(after) > 1, "the controller started over instead of renewing its session"
        new_zid, old_zid = renewed.rsplit("zid ", 1)[1].rstrip(")\n").split(", was ")
        assert new_zid != old_zid
    finally:
        if listener is not None:
            listener.session.close()
        ctl.send_signal(signal.SIGINT)
        assert ctl.wait(15) == 0, "".join(lines[-20:])
        router.terminate()
        router.wait(15)
    assert "Zenoh sessions renewed: 1" in "".join(lines), "".join(lines[-5:])
