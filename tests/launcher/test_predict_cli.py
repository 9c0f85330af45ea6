"""``deepracing predict`` as a user runs it, against a real ``deepracing server`` (token, HTTP and Zenoh) on loopback."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

pytest.importorskip("zenoh")
pytest.importorskip("httpx")

from launcher.predict import DEFAULT_CAMERA, camera_from_model_info, project_to_image
from tests.launcher.cli_helpers import assert_usage_error, run_cli
from tests.launcher.predict_helpers import TOKEN, de_casteljau, server_api, start_server, window
from tests.net_helpers import free_port


@pytest.fixture(scope="module")
def server():
    srv = start_server([], f"tcp/127.0.0.1:{free_port()}")
    try:
        yield srv
    finally:
        srv.stop()


def _write(tmp_path, images, stem="f") -> list[str]:
    paths = []
    for i, img in enumerate(images):
        p = tmp_path / f"{stem}{i}.png"
        assert cv2.imwrite(str(p), img[..., ::-1])
        paths.append(str(p))
    return paths


def _video(path, n: int) -> list[np.ndarray]:
    """An MJPG video of ``n`` frames; returns the frames as a reader decodes them (RGB)."""
    rng = np.random.default_rng(n)
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30, (200, 66))
    for _ in range(n):
        w.write(cv2.GaussianBlur(rng.integers(0, 256, (66, 200, 3), dtype=np.uint8), (9, 9), 3))
    w.release()
    cap, out = cv2.VideoCapture(str(path)), []
    while len(out) < n:
        ok, img = cap.read()
        assert ok
        out.append(img[..., ::-1].copy())
    cap.release()
    return out


def test_http_and_zenoh_print_the_servers_answer(server, tmp_path):
    images = window(11)
    files = _write(tmp_path, images)
    expect = server_api(server.url, images, samples=9)
    r = run_cli("predict", "--http", server.url, "--token", TOKEN, "--samples", "9", "--json", *files)
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout)
    assert got["control_points"] == expect["control_points"]
    cp = np.array(got["control_points"])
    np.testing.assert_allclose(np.array(got["trajectory"])[:, 1:], de_casteljau(cp, 9), rtol=0, atol=1e-9)
    z = run_cli("predict", "--zenoh", server.zenoh, "--car", "A", "--token", TOKEN, "--json", *files)
    assert z.returncode == 0, z.stderr
    assert json.loads(z.stdout)["control_points"] == expect["control_points"]
    text = run_cli("predict", "--http", server.url, "--token", TOKEN, *files)
    assert text.returncode == 0, text.stderr
    x, y = cp[-1]
    assert f"({x:.2f}, {y:.2f})" in text.stdout and "control points (order 7" in text.stdout


def test_a_video_window_and_the_png(server, tmp_path):
    frames = _video(tmp_path / "lap.avi", 7)
    expect = server_api(server.url, frames[1:6])  # the window ending at frame 5
    out = tmp_path / "out" / "path.png"
    r = run_cli("predict", "--http", server.url, "--token", TOKEN, "--at", "5", "--json", "--png", str(out), str(tmp_path / "lap.avi"))  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["control_points"] == expect["control_points"]
    assert "projected with the simulator's default camera" in r.stderr
    png = cv2.imread(str(out))
    assert png.shape == (264, 800 + 264, 3)  # the 200x66 frame x4, beside a square top-down panel
    green = (png[..., 1] > 200) & (png[..., 0] < 60) & (png[..., 2] < 60)
    assert green[:, :800].sum() > 50 and green[:, 800:].sum() > 50  # the path in the view and from above


def test_projection_of_the_default_camera():
    w, h = 1280, 720
    f = (w / 2) / math.tan(math.radians(DEFAULT_CAMERA["fov_deg"]) / 2)  # the simulator's focal length, px
    eye_h, eye_x = DEFAULT_CAMERA["height_m"], DEFAULT_CAMERA["forward_m"]
    far = project_to_image(np.array([[1e6, 0.0]]), w, h)[0]
    # the horizon sits tan(pitch)·f above the centre (pitch negative: the camera looks down)
    assert far[0] == pytest.approx(w / 2)
    assert far[1] == pytest.approx(h / 2 + f * math.tan(math.radians(DEFAULT_CAMERA["pitch_deg"])), abs=1e-3)
    # a ground point 10 m ahead of the eye, 2 m left: below the horizon by the ray's angle, left of centre
    p = project_to_image(np.array([[10.0 + eye_x, 2.0]]), w, h)[0]
    down = math.atan2(eye_h, 10.0) + math.radians(DEFAULT_CAMERA["pitch_deg"])
    depth = math.hypot(10.0, eye_h) * math.cos(down)
    assert p[1] == pytest.approx(h / 2 + f * math.tan(down), abs=1e-6)
    assert p[0] == pytest.approx(w / 2 - f * 2.0 / depth, abs=1e-6)
    assert np.isnan(project_to_image(np.array([[eye_x - 1.0, 0.0]]), w, h)).all()  # behind the eye


def test_the_camera_a_model_listing_reports():
    assert camera_from_model_info({"model_id": "m"}) is None  # today's /v1/models: the default camera
    extra = {"camera_hfov_deg": "90.0", "camera_pitch_deg": "-5", "camera_height_m": "1.2", "output_scale": 19.6}
    want = {"fov_deg": 90.0, "pitch_deg": -5.0, "height_m": 1.2}
    assert camera_from_model_info({"extra": extra}) == want  # the checkpoint metadata's names
    assert camera_from_model_info(extra) == want
    assert camera_from_model_info({"camera": {"fov_deg": 70, "aspect": 2.0, "junk": 1}}) == {
        "fov_deg": 70.0,
        "aspect": 2.0,
    }
    # a wider field of view puts the same point nearer the centre
    p80 = project_to_image(np.array([[20.0, 3.0]]), 200, 66)[0]
    p90 = project_to_image(np.array([[20.0, 3.0]]), 200, 66, camera_from_model_info({"extra": extra}))[0]
    assert abs(p90[0] - 100) < abs(p80[0] - 100)


def test_user_mistakes_are_one_line(server, tmp_path):
    files = _write(tmp_path, window(12))
    assert_usage_error(run_cli("predict", "--http", server.url, *files), "401", "--token")
    assert_usage_error(run_cli("predict", "--http", server.url, "--token", "nope", *files), "401", "refused")
    assert_usage_error(run_cli("predict", "--zenoh", server.zenoh, "--token", "nope", *files), "unauthorized")
    port = free_port()
    assert_usage_error(run_cli("predict", "--http", f"http://127.0.0.1:{port}", *files), "connection refused")
    assert_usage_error(run_cli("predict", "--http", "htp:/127.0.0.1", *files), "is not http(s)://")
    assert_usage_error(run_cli("predict", "--zenoh", f"tcp/127.0.0.1:{port}", *files), "cannot reach")
    args = ("predict", "--http", server.url, "--token", TOKEN)
    assert_usage_error(run_cli(*args, *files[:4], str(tmp_path / "gone.png")), "gone.png", "no such image file")
    (tmp_path / "bad.png").write_bytes(b"\x89PNG but not really")
    assert_usage_error(run_cli(*args, *files[:4], str(tmp_path / "bad.png")), "bad.png", "not a readable image")
    assert_usage_error(run_cli(*args, *files[:3]), "3 image(s)", "window of 5")
    _video(tmp_path / "short.avi", 3)
    assert_usage_error(run_cli(*args, str(tmp_path / "short.avi")), "short.avi", "3 frame(s)", "needs 5")
    assert_usage_error(run_cli(*args, str(tmp_path / "none.mp4")), "none.mp4", "no such video file")
    assert_usage_error(run_cli("predict", *files), "one of the arguments --http --zenoh is required")
