"""protocol.predict_client against a real ``deepracing server`` (HTTPS + token, Zenoh tcp/ and tls/) on loopback.

The certificates come from ``deepracing certs``; every answer is checked against the server's own
HTTP API for the same window (multipart PNGs through httpx) and the curve against de Casteljau.
"""

from __future__ import annotations

import subprocess
import sys
import time

import cv2
import numpy as np
import pytest

pytest.importorskip("zenoh")
pytest.importorskip("httpx")

from protocol.predict_client import (
    HttpPredictClient,
    PredictError,
    ZenohPredictClient,
    load_images,
    read_video,
)
from tests.launcher.cli_helpers import CLI, run_cli
from tests.launcher.predict_helpers import TOKEN, de_casteljau, server_api, start_server, window
from tests.net_helpers import free_port, start_logged, wait_line


@pytest.fixture(scope="module")
def secure(tmp_path_factory):
    pki = tmp_path_factory.mktemp("pki")
    made = run_cli("certs", str(pki), "server=127.0.0.1,localhost", timeout=60)
    assert made.returncode == 0, made.stderr
    tcp, tls = f"tcp/127.0.0.1:{free_port()}", f"tls/127.0.0.1:{free_port()}"
    zflags = ["--zenoh-ca", str(pki / "ca.pem"), "--zenoh-cert", str(pki / "server.pem"), "--zenoh-key", str(pki / "server.key")]  # fmt: skip
    srv = start_server(
        ["--tls-cert", str(pki / "server.pem"), "--tls-key", str(pki / "server.key"), "--listen", tls, *zflags], tcp
    )
    assert srv.url.startswith("https://"), srv.out
    try:
        yield srv, pki, tcp, tls
    finally:
        srv.stop()


def test_https_answer_equals_the_servers_api_and_the_curve_is_the_bezier_of_its_points(secure):
    srv, pki, _tcp, _tls = secure
    images = window(1)
    with HttpPredictClient(srv.url, token=TOKEN, ca=pki / "ca.pem") as client:
        info = client.models()[0]
        assert (info["context_length"], info["image_width"], info["image_height"]) == (5, 200, 66)
        got = client.predict(images, samples=17)
    expect = server_api(srv.url, images, samples=17, ca=pki / "ca.pem")
    assert got.control_points.shape == (info["bezier_order"] + 1, 2)
    # the shipped checkpoint carries a calibration (1.06), so the client's 1.0 default cannot pass for it
    assert got.speed_scale == info["speed_scale"] == expect["speed_scale"]
    np.testing.assert_array_equal(got.control_points, np.array(expect["control_points"]))
    assert got.trajectory.shape == (17, 3)
    np.testing.assert_allclose(got.trajectory[:, 1:], de_casteljau(got.control_points, 17), rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.trajectory[:, 0], np.linspace(0, info["horizon_s"], 17), atol=1e-12)
    np.testing.assert_allclose(got.sample(9)[:, 1:], de_casteljau(got.control_points, 9), rtol=0, atol=1e-9)
    # a different window gives a different path (the answer is not a constant)
    other = server_api(srv.url, window(2), ca=pki / "ca.pem")
    assert not np.allclose(np.array(other["control_points"]), got.control_points)


def test_zenoh_tcp_and_tls_answers_equal_the_servers_http_api(secure):
    srv, pki, tcp, tls = secure
    images = window(3)
    expect = np.array(server_api(srv.url, images, ca=pki / "ca.pem")["control_points"])
    for ep, ca in ((tcp, None), (tls, pki / "ca.pem")):
        with ZenohPredictClient(ep, car="A", token=TOKEN, ca=ca) as client:
            got = client.predict(images)
        np.testing.assert_array_equal(got.control_points, expect)
        n = len(got.trajectory)
        np.testing.assert_allclose(got.trajectory[:, 1:], de_casteljau(expect, n), rtol=0, atol=1e-9)


def test_token_is_required_and_a_wrong_one_refused(secure):
    srv, pki, tcp, _tls = secure
    images = window(4)
    for token in (None, "wrong"):
        with pytest.raises(PredictError, match="401 unauthorized") as err:
            HttpPredictClient(srv.url, token=token, ca=pki / "ca.pem").predict(images)
        assert err.value.status == 401
        with ZenohPredictClient(tcp, car="A", token=token) as client, pytest.raises(PredictError) as zerr:
            client.predict(images)
        assert zerr.value.code == "unauthorized"


def test_https_needs_the_ca_and_transport_mistakes_are_one_line(secure):
    srv, _pki, _tcp, tls = secure
    with pytest.raises(PredictError, match="not trusted") as err:
        HttpPredictClient(srv.url, token=TOKEN).models()  # the system CAs do not know ours
    assert err.value.code == "tls"
    with pytest.raises(PredictError, match="is it HTTPS"):  # plain HTTP to an HTTPS port
        HttpPredictClient(srv.url.replace("https://", "http://"), token=TOKEN).models()
    port = free_port()  # nothing listens there
    with pytest.raises(PredictError, match="connection refused") as err:
        HttpPredictClient(f"http://127.0.0.1:{port}").models()
    assert err.value.code == "refused"
    for bad in ("ftp://127.0.0.1:1", "http://", "http://127.0.0.1:99999", "127.0.0.1:8080"):
        with pytest.raises(PredictError, match="is not http") as err:
            HttpPredictClient(bad)
        assert err.value.code == "bad_url"
    with pytest.raises(PredictError, match="needs the CA"):
        ZenohPredictClient(tls, token=TOKEN)
    with pytest.raises(PredictError, match="cannot reach"):
        ZenohPredictClient(f"tcp/127.0.0.1:{port}", token=TOKEN)
    with pytest.raises(PredictError, match="is not PROTOCOL/ADDRESS"):
        ZenohPredictClient("127.0.0.1:7447")
    with pytest.raises(PredictError, match="car id"):
        ZenohPredictClient(f"tcp/127.0.0.1:{port}", car="a/b")


def test_wrong_window_is_the_servers_one_line_error(secure):
    srv, pki, tcp, _tls = secure
    with pytest.raises(PredictError, match="needs 5") as err:
        HttpPredictClient(srv.url, token=TOKEN, ca=pki / "ca.pem").predict(window(5, c=3))
    assert err.value.status == 422
    with ZenohPredictClient(tcp, token=TOKEN) as client, pytest.raises(PredictError, match="needs 5"):
        client.predict(window(5, c=4))


def test_images_and_videos_from_files(tmp_path):
    imgs = window(6, c=2)
    for i, img in enumerate(imgs):
        cv2.imwrite(str(tmp_path / f"f{i}.png"), img[..., ::-1])
    got = load_images([tmp_path / "f0.png", tmp_path / "f1.png"])
    assert all(np.array_equal(a, b) for a, b in zip(got, imgs, strict=True))  # RGB back as written
    (tmp_path / "junk.png").write_bytes(b"not an image")
    with pytest.raises(PredictError, match="not a readable image"):
        load_images([tmp_path / "junk.png"])
    with pytest.raises(PredictError, match="no such image file"):
        load_images([tmp_path / "missing.png"])
    video = tmp_path / "v.avi"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 30, (200, 66))
    for i in range(7):
        w.write(np.full((66, 200, 3), 30 * i, np.uint8))
    w.release()
    frames = read_video(video, 5, last=6)  # frames 2..6
    assert len(frames) == 5
    np.testing.assert_allclose([f.mean() for f in frames], [60, 90, 120, 150, 180], atol=3)
    assert len(read_video(video, 5)) == 5  # the first full window
    with pytest.raises(PredictError, match="7 frame"):
        read_video(video, 8)
    with pytest.raises(PredictError, match="not a readable video"):
        read_video(tmp_path / "junk.png", 5)


def test_client_imports_no_torch_server_or_other_roles():
    code = (
        "import sys, protocol.predict_client as c; c.encode_window([__import__('numpy').zeros((2,2,3),'uint8')]);"
        "bad=[m for m in sys.modules if m.split('.')[0] in ('torch','inference_server','capture_agent','controller',"
        "'simulator','training','evaluation','launcher','fastapi','httpx')]; print(bad)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_through_the_secure_router_an_observer_may_query_and_a_cars_agent_may_not(tmp_path):
    """``deepracing router`` with mutual TLS and the fleet ACL between the client and the server."""
    pki = tmp_path / "pki"
    made = run_cli("certs", str(pki), "router", "server-gpu0", "observer", "agent-A", timeout=60)
    assert made.returncode == 0, made.stderr

    def tls(cn: str) -> list[str]:
        return ["--zenoh-ca", str(pki / "ca.pem"), "--zenoh-cert", str(pki / f"{cn}.pem"), "--zenoh-key", str(pki / f"{cn}.key"), "--zenoh-mtls"]  # fmt: skip

    ep = f"tls/127.0.0.1:{free_port()}"
    router_argv = [*CLI, "router", "--listen", ep, *tls("router"), "--cars", "A", "--servers", "gpu0", "--observers", "observer"]  # fmt: skip
    router, rout = start_logged(router_argv)
    srv = None
    try:
        wait_line(router, rout, "access control on", 60)
        srv = start_server(["--name", "gpu0", "--mode", "client", "--connect", ep, *tls("server-gpu0")], None)
        images = window(7)
        expect = np.array(server_api(srv.url, images)["control_points"])
        cred = {"ca": pki / "ca.pem", "cert": pki / "observer.pem", "key": pki / "observer.key"}
        got, deadline = None, time.monotonic() + 30  # until the server's queryable has reached the router
        with ZenohPredictClient(ep, car="A", token=TOKEN, timeout_s=2, **cred) as client:
            while got is None and time.monotonic() < deadline:
                try:
                    got = client.predict(images)
                except PredictError as exc:
                    assert exc.code == "no_reply", exc
        assert got is not None, "the observer's query was never answered"
        np.testing.assert_array_equal(got.control_points, expect)
        agent = {"ca": pki / "ca.pem", "cert": pki / "agent-A.pem", "key": pki / "agent-A.key"}
        with ZenohPredictClient(ep, car="A", token=TOKEN, timeout_s=2, **agent) as client:
            with pytest.raises(PredictError) as err:  # the router drops a car's agent's query
                client.predict(images)
            assert err.value.code == "no_reply"
        with pytest.raises(PredictError, match="cannot reach"):  # mutual TLS: no certificate, no session
            ZenohPredictClient(ep, car="A", token=TOKEN, ca=pki / "ca.pem", timeout_s=2)
    finally:
        if srv is not None:
            srv.stop()
        router.terminate()
        try:
            router.wait(20)
        except subprocess.TimeoutExpired:
            router.kill()
            router.wait(5)
