"""The server over real Zenoh sessions on loopback: predictions per car, readiness, the queryable, garbage."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
import zenoh

from inference_server.service import InferenceService
from inference_server.window import encode_window
from protocol import keys
from protocol.messages import FrameMeta, Prediction
from tests.inference_server.serving_helpers import (
    client_session,
    frame_bytes,
    settings,
    small_model,
)
from tests.net_helpers import free_port, wait_for


@pytest.fixture
def served():
    port = free_port()
    svc = InferenceService(settings(port), model=small_model("bezier", speed_scale=1.1))
    svc.start()
    client = client_session(port)
    yield svc, client
    client.close()
    svc.stop()


def test_frames_of_two_cars_become_predictions_and_readiness_is_a_token(served):
    svc, client = served
    assert wait_for(lambda: len(list(client.liveliness().get(keys.alive_pattern("server"), timeout=1.0))) > 0, 5)
    got: dict[str, list[Prediction]] = {"a": [], "b": []}
    sub = client.declare_subscriber(
        keys.all_cars("prediction"),
        lambda s: got[keys.car_of(str(s.key_expr))].append(Prediction.from_bytes(s.payload.to_bytes())),
    )
    pubs = {car: client.declare_publisher(keys.frame(car)) for car in got}
    time.sleep(0.3)
    c = svc.engine.context
    # frames at 50 Hz until each car has 5 predictions: a slow CPU (AVX2 only, loaded) serves fewer
    # frames per second, not other numbers; bounded in count and time
    sent, deadline = 0, time.monotonic() + 30.0
    while sent < 1500 and time.monotonic() < deadline and (sent < c + 10 or not all(len(v) >= 5 for v in got.values())):
        for car, pub in pubs.items():
            pub.put(frame_bytes(car, sent)[0])
        sent += 1
        time.sleep(0.02)
    assert wait_for(lambda: all(len(v) >= 5 for v in got.values()), 10)
    for car, preds in got.items():
        p = preds[-1]
        assert p.car_id == car and p.order == 7 and len(p.control_points) == 8
        assert c - 1 <= p.frame_id < sent and p.model_id == "bezier"
        assert p.speed_scale == 1.1  # the checkpoint's calibration travels with every prediction
        t = p.timing
        assert None not in (t.transport_ms, t.queue_ms, t.preprocess_ms, t.model_ms, t.total_ms)
        assert 0 <= t.transport_ms < t.total_ms < 5000
    # garbage on a frame key: counted, the server keeps serving
    pubs["a"].put(b"\x00" * 100)
    pubs["a"].put(b"DRF1" + b"\xff" * 60)
    n = len(got["b"])
    for i in range(sent, sent + 5):
        pubs["b"].put(frame_bytes("b", i)[0])
        time.sleep(0.02)
    assert wait_for(lambda: len(got["b"]) > n, 10)
    text = svc.metrics.registry.get_sample_value(
        "deepracing_server_frames_dropped_total", {"reason": "malformed_frame"}
    )
    assert text == 2
    sub.undeclare()


def test_queryable_answers_a_window_and_refuses_bad_ones_with_a_reason(served):
    svc, client = served
    c = svc.engine.context
    frames = [
        (
            FrameMeta(car_id="q", frame_id=i, capture_time_ns=i, width=200, height=66),
            np.full((66, 200, 3), i * 20, np.uint8),
        )
        for i in range(c)
    ]
    replies = list(client.get(keys.predict_query("q"), payload=encode_window(frames), timeout=10.0))
    assert len(replies) == 1 and replies[0].ok is not None
    body = json.loads(replies[0].ok.payload.to_bytes())
    assert len(body["control_points"]) == 8 and body["frame_id"] == c - 1 and len(body["trajectory"]) == 30
    assert body["speed_scale"] == 1.1
    expect = svc.engine.predict_window(np.stack([f[1] for f in frames])[None])[0]
    np.testing.assert_allclose(np.array(body["control_points"]), expect, rtol=1e-5, atol=1e-6)
    for payload, code in (
        (encode_window(frames[:2]), "wrong_count"),
        (b"\x05\x00\x00\x00abc", "malformed_window"),
        (b"", "malformed_window"),
    ):
        r = list(client.get(keys.predict_query("q"), payload=payload, timeout=10.0))
        assert r[0].err is not None, code
        assert json.loads(r[0].err.payload.to_bytes())["error"]["code"] == code


def test_a_slow_consumer_drops_old_frames_instead_of_queueing(served):
    svc, client = served
    pub = client.declare_publisher(keys.frame("burst"), congestion_control=zenoh.CongestionControl.BLOCK)
    time.sleep(0.3)
    for i in range(200):  # far faster than one prediction per frame on this box
        pub.put(frame_bytes("burst", i, seed=0)[0])
    assert wait_for(
        lambda: (
            svc.metrics.registry.get_sample_value("deepracing_server_frames_received_total", {"car": "burst"})
            is not None
        ),
        5,
    )
    time.sleep(1.0)
    received = svc.metrics.registry.get_sample_value("deepracing_server_frames_received_total", {"car": "burst"})
    stale = svc.metrics.registry.get_sample_value("deepracing_server_frames_dropped_total", {"reason": "stale"}) or 0
    assert received + stale == 200
    assert svc.pipeline.sessions.sessions["burst"].last_meta.frame_id == 199
