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
from tests.inference_server.serving_helpers import settings, small_model
from tests.net_helpers import free_port


@pytest.fixture(scope="module")
def api():
    svc = InferenceService(
        settings(free_port(), http=True, http_port=0, token="s3cret", max_body_bytes=1_000_000),
        model=small_model("bezier", speed_scale=1.1),  # a calibrated checkpoint: the answers carry it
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
    assert models[0]["speed_scale"] == 1.1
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
    assert body["speed_scale"] == 1.1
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


def test_a_prefix_or_a_longer_token_is_refused_too(api):
    svc, _ = api
    for given in ("Bearer s3cre", "Bearer s3cret2", "Bearer s3cretX", "s3cret", "bearer s3cret"):
        r = httpx.get(f"http://127.0.0.1:{svc.http.port}/v1/models", headers={"Authorization": given})
        assert r.status_code == 401, given


def test_the_zenoh_queryable_asks_for_the_same_token(api):
    """A query without the token gets an ``unauthorized`` error reply; attachment or ``token=`` pass."""
    import json

    import zenoh

    from protocol import keys
    from protocol.zenoh_config import ZenohSettings

    svc, _ = api
    session = zenoh.open(zenoh.Config.from_json5(ZenohSettings(connect=svc.settings.zenoh.listen).to_json5()))
    try:
        c, (h, w) = svc.engine.context, svc.engine.shape[:2]
        frames = [
            (FrameMeta(car_id="q", frame_id=i, capture_time_ns=i, width=w, height=h), np.zeros((h, w, 3), np.uint8))
            for i in range(c)
        ]
        window = encode_window(frames)

        def ask(selector: str, **kw) -> tuple[bool, dict]:
            replies = list(session.get(selector, payload=window, timeout=10.0, **kw))
            assert len(replies) == 1
            r = replies[0]
            return r.ok is not None, json.loads((r.ok or r.err).payload.to_bytes())

        key = keys.predict_query("q")
        ok, body = ask(key)
        assert not ok and body["error"]["code"] == "unauthorized"
        ok, body = ask(key, attachment=b"nope")
        assert not ok and body["error"]["code"] == "unauthorized"
        ok, body = ask(f"{key}?token=s3cre")
        assert not ok and body["error"]["code"] == "unauthorized"
        ok, body = ask(key, attachment=b"s3cret")
        assert ok and len(body["control_points"]) > 1
        ok, body = ask(f"{key}?token=s3cret")
        assert ok and body["frame_id"] == c - 1
    finally:
        session.close()


def test_beyond_loopback_the_server_refuses_to_start_without_a_token():
    from inference_server.config import ServerSettings
    from protocol.errors import UsageError
    from protocol.zenoh_config import ZenohSettings

    for kw in (
        {"http": True, "http_host": "0.0.0.0"},
        {"http": True, "http_host": "10.0.0.2"},
        {"http": False, "zenoh": ZenohSettings(listen=["tcp/0.0.0.0:7447"])},
        {"http": False, "zenoh": ZenohSettings(mode="client", connect=["tcp/gpu-box.lan:7447"])},
    ):
        s = ServerSettings(**kw)
        with pytest.raises(UsageError, match="beyond loopback"):
            s.check_exposure()
        with pytest.raises(UsageError, match="beyond loopback"):
            InferenceService(s, load=False).open_http() if s.http else InferenceService(s, load=False).open_session()
        ServerSettings(**kw, token="t").check_exposure()  # a token: fine
    for host in ("127.0.0.1", "127.0.0.5", "localhost", "::1"):  # loopback is trusted, as in the demo
        ServerSettings(http=True, http_host=host).check_exposure()


def test_https_with_a_certificate(tmp_path):
    pytest.importorskip("cryptography")
    from launcher.certs import ensure_ca, issue

    ca = ensure_ca(tmp_path)
    got = issue(tmp_path, "server-gpu0")
    svc = InferenceService(
        settings(None, http=True, http_port=0, tls_cert=got.cert, tls_key=got.key), model=small_model("bezier")
    )
    svc.open_http()
    try:
        assert svc.http.scheme == "https"
        import ssl

        trust = ssl.create_default_context(cafile=str(ca.cert))
        r = httpx.get(f"https://127.0.0.1:{svc.http.port}/healthz", verify=trust, timeout=10)
        assert r.status_code == 200
        with pytest.raises(httpx.HTTPError):  # plain HTTP to the TLS port gets no answer
            httpx.get(f"http://127.0.0.1:{svc.http.port}/healthz", timeout=5)
        with pytest.raises(httpx.HTTPError):  # a client that does not trust our CA refuses the server
            httpx.get(f"https://127.0.0.1:{svc.http.port}/healthz", timeout=5)
    finally:
        svc.stop()


def test_a_bad_https_key_is_one_line(tmp_path):
    from protocol.errors import UsageError

    (tmp_path / "c.pem").write_text("not a certificate")
    (tmp_path / "k.pem").write_text("not a key")
    svc = InferenceService(
        settings(None, http=True, http_port=0, tls_cert=tmp_path / "c.pem", tls_key=tmp_path / "k.pem"), load=False
    )
    with pytest.raises(UsageError, match="--tls-cert"):
        svc.open_http()
