"""The server's Zenoh side survives its router going away: a fresh session, everything declared again.

Real processes and sessions on loopback: ``deepracing router`` is killed and started again on the same
port; the server (client mode, a small real model) runs in this process. After the renewal a car on
the new router gets predictions for its frames again, a predict query is answered, the server's
liveliness token is there, and the server it shared its cars with before the loss no longer counts.
(Why a fresh session, and the recovery it buys across a cut link: protocol/session_renewal.py and
tests/launcher/test_multihost_netns.py.)
"""

from __future__ import annotations

import contextlib
import json
import signal
import threading

import numpy as np
import pytest

from tests.inference_server.serving_helpers import frame_bytes, small_model
from tests.launcher.cli_helpers import CLI
from tests.net_helpers import free_port, start_logged, wait_for, wait_line

zenoh = pytest.importorskip("zenoh")

NAME = "renewing"
GHOST = "ghost"  # another server's token, alive on the first router only


def _router(port: int):
    proc, lines = start_logged([*CLI, "router", "--listen", f"tcp/127.0.0.1:{port}"])
    wait_line(proc, lines, "listening on")
    return proc


def _car_of_ours() -> str:
    """A car that rendezvous hashing gives this server with the ghost alive too (so it is served both times)."""
    from inference_server.sharding import owner

    return next(c for c in (f"car{i}" for i in range(100)) if owner(c, [NAME, GHOST]) == NAME)


class Car:
    """The far side on the router: the car's frame publisher, its predictions, and maybe the ghost's token."""

    def __init__(self, endpoint: str, car: str, ghost: bool):
        from protocol import keys
        from protocol.zenoh_config import ZenohSettings

        self.predictions: list[int] = []
        cfg = ZenohSettings(mode="client", connect=[endpoint]).to_json5()
        self.session = zenoh.open(zenoh.Config.from_json5(cfg))
        self.sub = self.session.declare_subscriber(
            keys.prediction(car), lambda s: self.predictions.append(json.loads(s.payload.to_bytes())["frame_id"])
        )
        self.frames = self.session.declare_publisher(keys.frame(car), congestion_control=zenoh.CongestionControl.DROP)
        self.ghost = self.session.liveliness().declare_token(keys.alive("server", GHOST)) if ghost else None

    def close(self) -> None:
        self.session.close()


def test_the_server_renews_its_session_and_declares_everything_again():
    from inference_server.config import ServerSettings
    from inference_server.service import InferenceService
    from inference_server.window import encode_window
    from protocol import keys
    from protocol.messages import FrameMeta
    from protocol.zenoh_config import ZenohSettings

    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    car_id = _car_of_ours()
    router = _router(port)
    settings = ServerSettings(
        zenoh=ZenohSettings(mode="client", connect=[ep]),
        name=NAME,
        accel="eager",
        threads=1,
        warmup_iters=1,
        http=False,
        status_interval_s=0,
    )
    svc = InferenceService(settings, model=small_model("bezier"))
    svc.start()
    car: Car | None = None
    current: list[Car] = []
    stop = threading.Event()

    def stream() -> None:  # the agent: a frame every 20 ms to whichever car session is open, bounded
        frame_id = 0
        while not stop.wait(0.02) and frame_id < 20_000:
            if current:
                payload = frame_bytes(car_id, frame_id, seed=frame_id % 7)[0]
                with contextlib.suppress(Exception):  # the car's session closing under the test's hands
                    current[-1].frames.put(payload)
            frame_id += 1

    streamer = threading.Thread(target=stream, daemon=True)
    streamer.start()
    try:
        node = svc.node
        assert node.renewal is not None, "a client session of the server's own must be renewable"
        car = Car(ep, car_id, ghost=True)
        current.append(car)
        assert wait_for(lambda: node.shard.live() == sorted([NAME, GHOST]), 15), node.shard.live()
        assert wait_for(lambda: car.predictions, 30), "no prediction before the loss"
        old_zid = str(node.session.info.zid())

        router.send_signal(signal.SIGKILL)
        router.wait(10)
        current.clear()
        car.close()
        router = _router(port)
        assert wait_for(lambda: svc.renewals == 1, 30), "the server never renewed its session"
        assert str(node.session.info.zid()) != old_zid

        car = Car(ep, car_id, ghost=False)
        current.append(car)
        assert wait_for(lambda: car.predictions, 30), "no prediction after the renewal"
        assert wait_for(lambda: node.shard.live() == [NAME], 10), f"the ghost still counts: {node.shard.live()}"
        tokens = list(car.session.liveliness().get(keys.alive_pattern("server"), timeout=5.0))
        assert [str(r.ok.key_expr) for r in tokens if r.ok is not None] == [keys.alive("server", NAME)]

        c = svc.engine.context
        frames = [
            (FrameMeta(car_id="q", frame_id=i, capture_time_ns=i, width=200, height=66), frame_bytes("q", i)[1])
            for i in range(c)
        ]
        replies = list(car.session.get(keys.predict_query("q"), payload=encode_window(frames), timeout=15.0))
        assert len(replies) == 1 and replies[0].ok is not None, "the predict queryable is gone after the renewal"
        body = json.loads(replies[0].ok.payload.to_bytes())
        expect = svc.engine.predict_window(np.stack([f[1] for f in frames])[None])[0]
        np.testing.assert_allclose(np.array(body["control_points"]), expect, rtol=1e-5, atol=1e-6)

        assert svc.metrics.registry.get_sample_value("deepracing_server_zenoh_renewals") == 1
        assert "Zenoh session renewed 1 time(s)" in svc.status_line()
        assert node.errors == 0
    finally:
        stop.set()
        streamer.join(5)
        svc.stop()
        if car is not None:
            car.close()
        router.terminate()
        router.wait(15)


def test_a_peer_or_a_borrowed_session_is_not_renewed():
    """Peer mode keeps Zenoh's own behaviour, and a session handed to ``start`` is the caller's to manage."""
    from inference_server.config import ServerSettings
    from inference_server.service import InferenceService
    from protocol.zenoh_config import ZenohSettings

    port = free_port()
    base = {"accel": "eager", "threads": 1, "warmup_iters": 1, "http": False, "status_interval_s": 0}
    peer = ZenohSettings(listen=[f"tcp/127.0.0.1:{port}"])
    client = ZenohSettings(mode="client", connect=[f"tcp/127.0.0.1:{free_port()}"])
    borrowed = zenoh.open(zenoh.Config.from_json5(ZenohSettings().to_json5()))
    try:
        for z, session in ((peer, None), (client, borrowed)):
            svc = InferenceService(ServerSettings(zenoh=z, name="p", **base), model=small_model("bezier"))
            svc.start(session)
            try:
                assert svc.node.renewal is None and svc.renewals == 0
                assert svc.metrics.registry.get_sample_value("deepracing_server_zenoh_renewals") is None
                assert "renewed" not in svc.status_line()
            finally:
                svc.stop()
    finally:
        borrowed.close()
