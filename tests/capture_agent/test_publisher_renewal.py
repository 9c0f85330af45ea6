"""The agent's Zenoh side survives its router going away: a fresh session, everything declared again.

Real processes: ``deepracing router`` on loopback, killed and started again on the same port; the
agent's publisher (client mode) in this process. After the renewal a listener on the new router gets
the car's frames and telemetry again, and a command sent to the car reaches the agent's handler.
"""

from __future__ import annotations

import signal
import threading

import pytest

from tests.launcher.cli_helpers import CLI
from tests.net_helpers import free_port, start_logged, wait_for, wait_line

zenoh = pytest.importorskip("zenoh")


def _router(port: int):
    proc, lines = start_logged([*CLI, "router", "--listen", f"tcp/127.0.0.1:{port}"])
    wait_line(proc, lines, "listening on")
    return proc


class Peer:
    """The far side of the car on the router: counts frames and telemetry, sends commands."""

    def __init__(self, endpoint: str):
        from protocol import keys
        from protocol.zenoh_config import ZenohSettings

        self.got = {"frame": 0, "telemetry": 0}
        self.session = zenoh.open(zenoh.Config.from_json5(ZenohSettings(mode="client", connect=[endpoint]).to_json5()))
        for kind, key in (("frame", keys.frame("A")), ("telemetry", keys.telemetry("A"))):
            self.session.declare_subscriber(key, lambda _s, k=kind: self.got.__setitem__(k, self.got[k] + 1))
        self.commands = self.session.declare_publisher(keys.command("A"))

    def close(self) -> None:
        self.session.close()


def test_the_agent_publisher_renews_its_session_and_declares_everything_again():
    from capture_agent.publish import AgentPublisher
    from protocol.messages import Command, Telemetry, Vec3
    from protocol.zenoh_config import ZenohSettings

    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    router = _router(port)
    pub = AgentPublisher(ZenohSettings(mode="client", connect=[ep]), car="A")
    received: list[int] = []
    pub.on_command(lambda cmd, _t: received.append(cmd.sequence))
    tel = Telemetry(car_id="A", session_time=1.0, speed=10.0, position=Vec3(x=0, y=0, z=0),
                    forward=Vec3(x=0, y=0, z=1), receive_time_ns=1)  # fmt: skip
    stop = threading.Event()

    def stream() -> None:  # the capture loop: a frame and a telemetry message every 10 ms, whatever happens
        while not stop.wait(0.01):
            pub.frame_payload(b"frame")
            pub.telemetry(tel)

    streamer = threading.Thread(target=stream, daemon=True)
    streamer.start()
    peer = None
    try:
        peer = Peer(ep)
        assert wait_for(lambda: min(peer.got.values()) > 0, 15), peer.got
        router.send_signal(signal.SIGKILL)
        router.wait(10)
        peer.close()
        router = _router(port)
        assert wait_for(lambda: pub.renewal.renewals == 1, 30), "the publisher never renewed its session"
        peer = Peer(ep)
        assert wait_for(lambda: min(peer.got.values()) > 0, 15), f"nothing after the renewal: {peer.got}"
        for seq in range(1, 200):
            peer.commands.put(Command(steer=0.1, throttle=0.5, brake=0.0, sequence=seq).to_bytes())
            if wait_for(lambda: received, 0.05):
                break
        assert received, "no command reached the agent after the renewal"
        assert streamer.is_alive(), "a put failed while the session was swapped"
    finally:
        stop.set()
        streamer.join(5)
        pub.close()
        if peer is not None:
            peer.close()
        router.terminate()
        router.wait(15)
