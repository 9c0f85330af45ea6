"""Per-car windows, the encoder-feature cache, batching and config merging, with real (small) models."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from inference_server.config import load_settings
from inference_server.engine import Engine
from inference_server.metrics import ServerMetrics
from inference_server.pipeline import Arrival, Pipeline
from inference_server.sessions import CarSession, SessionTable
from protocol import bezier
from protocol.errors import UsageError
from protocol.messages import FrameMeta, Prediction
from tests.inference_server.serving_helpers import frame_bytes, settings, small_model


def _meta(i: int, t_ns: int | None = None) -> FrameMeta:
    return FrameMeta(frame_id=i, capture_time_ns=t_ns if t_ns is not None else i * 16_000_000, width=4, height=2)


def test_ring_keeps_last_c_frames_in_order_and_resets_on_gaps():
    s = CarSession("a", context=3)
    for i in range(5):
        s.push(_meta(i), torch.full((3, 2, 4), float(i)), torch.full((2,), float(i)), 0)
    feats, frames = s.window()
    assert feats[:, 0].tolist() == [2.0, 3.0, 4.0]
    assert frames[:, 0, 0, 0].tolist() == [2.0, 3.0, 4.0]
    assert s.ready
    assert s.push(_meta(7), torch.zeros(3, 2, 4), torch.zeros(2), 0)  # gap of 3 > max_frame_gap 1
    assert s.count == 1 and not s.ready
    assert s.push(_meta(2), torch.zeros(3, 2, 4), torch.zeros(2), 0)  # backwards: a new agent session
    assert not s.push(_meta(3), torch.zeros(3, 2, 4), torch.zeros(2), 0)
    assert s.push(_meta(4, t_ns=10**10), torch.zeros(3, 2, 4), torch.zeros(2), 0)  # capture clock jumped
    assert s.resets == 3


def test_idle_sessions_expire():
    t = SessionTable(context=2, idle_timeout_s=0.5)
    t.get("a").last_seen -= 1.0
    t.get("b")
    assert t.expire() == ["a"] and list(t.sessions) == ["b"]


@pytest.mark.parametrize("name", ["bezier", "waypoint_no3d"])
def test_cached_features_give_the_same_prediction_as_a_full_forward(name):
    model = small_model(name)
    engine = Engine(model, "cpu", "eager", 1)
    pipe = Pipeline(engine, settings(), ServerMetrics())
    c = engine.context
    frames = [frame_bytes("car1", i) for i in range(c + 3)]
    got = []
    for payload, _ in frames:  # one frame per step: each arrival costs one image through the encoder
        pipe.step([Arrival("car1", payload, 0)], lambda car, p: got.append(p))
    assert len(got) == 4 and [p.frame_id for p in got] == list(range(c - 1, c + 3))
    window = np.stack([img for _, img in frames[-c:]])
    full = engine.predict_window(window[None])[0]
    expect = full if name == "bezier" else bezier.fit(full.astype(np.float64), 7)
    np.testing.assert_allclose(np.array(got[-1].control_points), expect, rtol=1e-4, atol=1e-5)
    assert got[-1].order == 7 and got[-1].horizon_s == model.metadata.horizon_s


def test_cars_ready_together_share_one_head_batch_and_garbage_is_counted():
    engine = Engine(small_model("bezier_no3d"), "cpu", "eager", 1)
    metrics = ServerMetrics()
    pipe = Pipeline(engine, settings(), metrics)
    c = engine.context
    for i in range(c - 1):
        pipe.step([Arrival(car, frame_bytes(car, i)[0], 0) for car in ("a", "b", "c")], lambda *_: None)
    got = []
    arrivals = [Arrival(car, frame_bytes(car, c - 1)[0], 0) for car in ("a", "b", "c")]
    arrivals += [Arrival("d", b"garbage", 0), Arrival("e", frame_bytes("e", 0, h=10, w=10)[0], 0)]
    assert pipe.step(arrivals, lambda car, p: got.append(car)) == 3
    assert sorted(got) == ["a", "b", "c"]
    batch = {s.name: s.value for m in metrics.batch.collect() for s in m.samples}
    assert batch["deepracing_server_batch_size_count"] == 1 and batch["deepracing_server_batch_size_sum"] == 3
    drops = {
        s.labels["reason"]: s.value
        for m in metrics.frames_dropped.collect()
        for s in m.samples
        if s.name.endswith("_total")
    }
    assert drops == {"malformed_frame": 1, "wrong_shape": 1}


def test_frames_that_arrive_while_a_step_encodes_join_its_head_batch():
    """Cars publishing together arrive µs apart: the later ones must not always wait a whole step."""
    engine = Engine(small_model("bezier_no3d"), "cpu", "eager", 1)
    metrics = ServerMetrics()
    pipe = Pipeline(engine, settings(), metrics)
    cars = ("a", "b", "c", "d")
    published: list[str] = []
    for i in range(engine.context):
        late = [[Arrival(car, frame_bytes(car, i)[0], 0) for car in cars[1:]]]
        n = pipe.step([Arrival("a", frame_bytes("a", i)[0], 0)], lambda car, p: published.append(car), late.pop)
        assert not late  # handed over exactly once
    assert n == 4 and sorted(published) == sorted(cars)
    batch = {s.name: s.value for m in metrics.batch.collect() for s in m.samples}
    assert batch["deepracing_server_batch_size_count"] == 1 and batch["deepracing_server_batch_size_sum"] == 4
    assert pipe.step([], lambda *_: None, lambda: []) == 0


@pytest.mark.parametrize("scale", [1.0, 1.06])
def test_predictions_carry_a_calibrated_checkpoints_speed_scale_and_nothing_otherwise(scale):
    pipe = Pipeline(
        Engine(small_model("bezier_no3d", speed_scale=scale), "cpu", "eager", 1), settings(), ServerMetrics()
    )
    sent: list[bytes] = []
    for i in range(pipe.engine.context):
        pipe.step([Arrival("a", frame_bytes("a", i)[0], 0)], lambda car, p: sent.append(p.to_bytes()))
    assert len(sent) == 1
    # uncalibrated: the very bytes of a server before the field, which an older controller still reads
    assert (b"speed_scale" in sent[0]) == (scale != 1.0)
    assert Prediction.from_bytes(sent[0]).speed_scale == (None if scale == 1.0 else scale)


@pytest.mark.parametrize("steering", [None, "curvature"])
def test_predictions_carry_the_checkpoints_steering_law_and_nothing_otherwise(steering):
    pipe = Pipeline(
        Engine(small_model("bezier_no3d", steering=steering), "cpu", "eager", 1), settings(), ServerMetrics()
    )
    assert pipe.meta.steering == steering
    sent: list[bytes] = []
    for i in range(pipe.engine.context):
        pipe.step([Arrival("a", frame_bytes("a", i)[0], 0)], lambda car, p: sent.append(p.to_bytes()))
    assert len(sent) == 1
    assert (b"steering" in sent[0]) == (steering is not None)
    assert Prediction.from_bytes(sent[0]).steering == steering


def test_settings_precedence_defaults_file_env_flags(tmp_path, monkeypatch):
    cfg = tmp_path / "server.toml"
    cfg.write_text(
        '[server]\nhttp_port = 9001\ndevice = "cpu"\nname = "fromfile"\n[server.zenoh]\nmode = "client"\n'
        'connect = ["tcp/127.0.0.1:7000"]\n'
    )
    monkeypatch.setenv("DEEPRACING_SERVER_HTTP_PORT", "9002")
    monkeypatch.setenv("DEEPRACING_SERVER_NAME", "fromenv")
    s = load_settings(cfg, name="fromflag", http_port=None)
    assert (s.device, s.http_port, s.name, s.zenoh.mode) == ("cpu", 9002, "fromflag", "client")
    assert load_settings().http_host == "127.0.0.1"
    with pytest.raises(UsageError, match="device"):
        load_settings(device="tpu")
    bad = tmp_path / "bad.toml"
    bad.write_text("http_port = [")
    with pytest.raises(UsageError, match="not valid TOML"):
        load_settings(bad)


def test_end_to_end_models_answer_requests_but_publish_no_curve():
    engine = Engine(small_model("pilotnet"), "cpu", "eager", 1)
    pipe = Pipeline(engine, settings(), ServerMetrics())
    assert not pipe.publishes_curves
    got = []
    for i in range(3):
        pipe.step([Arrival("a", frame_bytes("a", i)[0], 0)], lambda car, p: got.append(p))
    assert got == []
    resp = pipe.predict_images(np.zeros((engine.context, 66, 200, 3), np.uint8))
    assert resp["control_points"] is None and set(resp["controls"]) == {"steer", "throttle"}


def test_waypoint_models_answer_with_their_waypoints_and_the_fitted_curve():
    engine = Engine(small_model("waypoint_no3d"), "cpu", "eager", 1)
    pipe = Pipeline(engine, settings(), ServerMetrics())
    resp = pipe.predict_images(np.full((engine.context, 66, 200, 3), 7, np.uint8), samples=5)
    wp = np.array(resp["waypoints"])
    assert wp.shape == (engine.metadata.num_waypoints, 2) and len(resp["control_points"]) == 8
    np.testing.assert_allclose(np.array(resp["control_points"]), bezier.fit(wp, 7), atol=1e-6)
    assert len(resp["trajectory"]) == 5


def test_jpeg_and_bgr_frames_are_served_like_raw_rgb():
    import cv2

    from protocol.frame_codec import encode_frame

    engine = Engine(small_model("bezier_no3d"), "cpu", "eager", 1)
    pipe = Pipeline(engine, settings(), ServerMetrics())
    img = np.zeros((66, 200, 3), np.uint8)
    img[:, :100] = (255, 0, 0)  # red left half (RGB)
    got = []
    for i in range(engine.context):
        if i % 2:
            ok, buf = cv2.imencode(".jpg", img[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])
            assert ok
            meta = FrameMeta(frame_id=i, capture_time_ns=i, width=200, height=66, encoding="jpeg")
            payload = encode_frame(meta, buf.tobytes())
        else:
            meta = FrameMeta(frame_id=i, capture_time_ns=i, width=200, height=66, pixel_format="bgr8")
            payload = encode_frame(meta, img[..., ::-1].copy())
        pipe.step([Arrival("j", payload, 0)], lambda car, p: got.append(p))
    assert len(got) == 1
    expect = engine.predict_window(np.stack([img] * engine.context)[None])[0]
    np.testing.assert_allclose(np.array(got[0].control_points), expect, atol=0.05 * (np.abs(expect).max() + 1))
