"""The HTTP API on a real uvicorn (free port) with an httpx client: happy paths and every clear error."""

from __future__ import annotations

import io

import cv2
import httpx
import numpy as np
import pytest

from inference_server.service import InferenceService
from inference_server.window import MEDIA_TYPE, encode_window
from protocol.messages import FrameMeta
from tests.inference_server.serving_helpers import free_port, settings, small_model


@pytest.fixture(scope="module")
def api():
    svc = InferenceService(
        settings(free_port(), http=True, http_port=0, token="s3cret", max_body_bytes=1_000_000),
        model=small_model("bezier"),
    )
    svc.start()
    client = httpx.Client(
        base_url=f"http://127.0.0.1:{svc.http.port}", timeout=30, headers={"Authorization": "Bearer s3cret"}
    )
    yield svc, client
    client.close()
    svc.stop()


def _png(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", img[..., ::-1])
    assert ok
    return buf.tobytes()


def _window(c: int, value: int = 0) -> np.ndarray:
    rng = np.random.default_rng(value)
    return rng.integers(0, 256, (c, 66, 200, 3), dtype=np.uint8)


def _npy(arr: np.ndarray) -> bytes:
    b = io.BytesIO()
    np.save(b, arr)
    return b.getvalue()


def test_ops_endpoints_and_openapi(api):
    svc, client = api
    assert client.get("/healthz").json()["status"] == "ok"
    assert client.get("/readyz").status_code == 200
    models = client.get("/v1/models").json()
    assert models[0]["model_id"] == "bezier" and models[0]["context_length"] == svc.engine.context
    spec = client.get("/openapi.json").json()
    assert (
        "/v1/predict" in spec["paths"] and MEDIA_TYPE in spec["paths"]["/v1/predict"]["post"]["requestBody"]["content"]
    )
    assert client.get("/docs").status_code == 200
    metrics = client.get("/metrics").text
    assert "deepracing_server_latency_seconds_bucket" in metrics and "deepracing_server_frames_dropped" in metrics


def test_predict_accepts_pngs_window_and_npy_with_the_same_answer(api):
    svc, client = api
    c = svc.engine.context
    win = _window(c)
    expect = svc.engine.predict_window(win[None])[0]
    files = [("images", (f"f{i}.png", _png(win[i]), "image/png")) for i in range(c)]
    r1 = client.post("/v1/predict", files=files, params={"samples": 11})
    assert r1.status_code == 200, r1.text
    body = r1.json()
    np.testing.assert_allclose(np.array(body["control_points"]), expect, rtol=1e-5, atol=1e-6)
    assert len(body["trajectory"]) == 11 and body["trajectory"][-1][0] == pytest.approx(body["horizon_s"])
    frames = [(FrameMeta(frame_id=10 + i, capture_time_ns=5, width=200, height=66), win[i]) for i in range(c)]
    r2 = client.post("/v1/predict", content=encode_window(frames), headers={"content-type": MEDIA_TYPE})
    assert r2.status_code == 200 and r2.json()["frame_id"] == 10 + c - 1
    r3 = client.post("/v1/predict", content=_npy(win.astype(np.float32)), headers={"content-type": "application/x-npy"})
    assert r3.json()["control_points"] == r2.json()["control_points"] == body["control_points"]


@pytest.mark.parametrize(
    ("kind", "status", "code"),
    [
        ("too_few_images", 422, "wrong_count"),
        ("wrong_size_png", 422, "wrong_shape"),
        ("not_an_image", 422, "bad_image"),
        ("nan_npy", 422, "non_finite"),
        ("wrong_shape_npy", 422, "wrong_shape"),
        ("not_npy", 422, "bad_npy"),
        ("truncated_window", 422, "malformed_window"),
        ("garbage_frame", 422, "malformed_frame"),
        ("text_body", 415, "unsupported_media_type"),
        ("oversized", 413, "body_too_large"),
        ("oversized_chunked", 413, "body_too_large"),
        ("bad_samples", 422, "invalid_request"),
    ],
)
def test_bad_requests_get_clear_json_errors_and_the_server_survives(api, kind, status, code):
    svc, client = api
    c = svc.engine.context
    win = _window(c)
    npy = {"content-type": "application/x-npy"}
    if kind == "too_few_images":
        r = client.post("/v1/predict", files=[("images", ("a.png", _png(win[0]), "image/png"))])
    elif kind == "wrong_size_png":
        r = client.post(
            "/v1/predict",
            files=[("images", ("a.png", _png(np.zeros((10, 20, 3), np.uint8)), "image/png")) for _ in range(c)],
        )
    elif kind == "not_an_image":
        r = client.post("/v1/predict", files=[("images", ("a.png", b"not a png", "image/png")) for _ in range(c)])
    elif kind == "nan_npy":
        bad = win.astype(np.float32)
        bad[0, 0, 0, 0] = np.nan
        r = client.post("/v1/predict", content=_npy(bad), headers=npy)
    elif kind == "wrong_shape_npy":
        r = client.post("/v1/predict", content=_npy(win[:, :10]), headers=npy)
    elif kind == "not_npy":
        r = client.post("/v1/predict", content=b"\x93NUMPYgarbage", headers=npy)
    elif kind == "truncated_window":
        r = client.post("/v1/predict", content=b"\xff\x00\x00\x00DRF1", headers={"content-type": MEDIA_TYPE})
    elif kind == "garbage_frame":
        r = client.post("/v1/predict", content=b"\x08\x00\x00\x00garbage!", headers={"content-type": MEDIA_TYPE})
    elif kind == "text_body":
        r = client.post("/v1/predict", content=b"hello", headers={"content-type": "text/plain"})
    elif kind == "oversized":
        r = client.post("/v1/predict", content=b"\0" * 1_200_000, headers=npy)
    elif kind == "oversized_chunked":
        r = client.post("/v1/predict", content=iter([b"\0" * 400_000] * 3), headers=npy)
    else:
        r = client.post("/v1/predict", content=_npy(win), headers=npy, params={"samples": 1})
    assert r.status_code == status, r.text
    err = r.json()["error"]
    assert err["code"] == code and len(err["message"]) > 5
    assert client.get("/healthz").status_code == 200


def test_auth_is_required_when_a_token_is_set(api):
    svc, _ = api
    for path in ("/v1/models", "/metrics"):
        r = httpx.get(f"http://127.0.0.1:{svc.http.port}{path}")
        assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
        assert r.json()["error"]["code"] == "unauthorized"
    wrong = httpx.get(f"http://127.0.0.1:{svc.http.port}/v1/models", headers={"Authorization": "Bearer nope"})
    assert wrong.status_code == 401
    assert httpx.get(f"http://127.0.0.1:{svc.http.port}/healthz").status_code == 200
