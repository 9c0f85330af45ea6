"""The crop geometry of ``deepracing calibrate`` (pinhole cameras), the agent's aspect check, and the
checkpoint metadata read without torch."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from capture_agent import cli
from capture_agent.calibrate import (
    Camera,
    check_aspect,
    crop_for,
    model_camera,
    read_checkpoint_metadata,
)
from capture_agent.resize import Roi
from protocol.errors import UsageError

REPO = Path(__file__).resolve().parents[2]
SHIPPED = REPO / "inference_server" / "checkpoints" / "bezier_no3d.pt"


def test_crop_against_a_hand_calculation() -> None:
    # model: 200x66, hfov 80°, pitch −2°; source 1920x1080 with a wider 100° camera, horizon on row 500
    model = Camera(80.0, -2.0, 200, 66)
    fx_s = 960 / math.tan(math.radians(50))  # 805.53
    pitch_s = math.degrees(math.atan((500 - 540) / fx_s))  # the horizon 40 rows above the centre
    crop = crop_for(model, Camera(100.0, pitch_s, 1920, 1080))
    # by hand: width = 1920 · tan 40° / tan 50° = 1920 · 0.839100 / 1.191754 = 1351.85
    assert crop.width == pytest.approx(1351.85, abs=0.01)
    # height fraction = tan(vfov_m/2) / tan(vfov_s/2); vfov from tan(v/2) = tan(h/2) · H/W
    tan_vm = math.tan(math.radians(40)) * 66 / 200
    tan_vs = math.tan(math.radians(50)) * 1080 / 1920
    assert crop.height / 1080 == pytest.approx(tan_vm / tan_vs, rel=1e-9)
    assert crop.height == pytest.approx(446.11, abs=0.01)
    # the source's horizon (row 500) lands on the model's: row 33 + 119.18 · tan(−2°) = 28.84 of 66
    fx_m = 100 / math.tan(math.radians(40))
    model_horizon = 33 + fx_m * math.tan(math.radians(-2))
    assert model_horizon == pytest.approx(28.838, abs=1e-3)
    assert crop.y + model_horizon * crop.height / 66 == pytest.approx(500.0, abs=1e-9)
    assert crop.x == pytest.approx((1920 - 1351.85) / 2, abs=0.01)
    assert crop.roi == Roi(284, 305, 1352, 446)


def test_same_camera_crops_a_band_of_full_width() -> None:
    # the simulator's 1280x720 screen through the same camera: the full width, 1280·66/200 = 422.4 rows
    crop = crop_for(Camera(80.0, -2.0, 200, 66), Camera(80.0, -2.0, 1280, 720))
    assert (crop.x, crop.width, crop.height) == pytest.approx((0.0, 1280.0, 422.4))
    assert crop.y == pytest.approx(360 - 211.2)
    assert crop.roi == Roi(0, 149, 1280, 422)


def test_a_narrower_source_is_a_usage_error() -> None:
    with pytest.raises(UsageError, match="widen"):
        crop_for(Camera(80.0, -2.0, 200, 66), Camera(60.0, -2.0, 1920, 1080))
    with pytest.raises(UsageError, match="vertically"):
        crop_for(Camera(80.0, -2.0, 200, 66), Camera(80.0, -40.0, 1920, 1080))


def _project(cam: Camera, az: float, el: float, x0: float = 0.0, y0: float = 0.0, scale: float = 1.0):
    """Pixel of a ray (azimuth right, elevation up, radians) through a camera pitched by cam.pitch_deg,
    as the simulator's renderer projects (camera-frame depth and vertical from forward/up)."""
    fw, rt, up = math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)
    th = math.radians(cam.pitch_deg)
    depth = fw * math.cos(th) + up * math.sin(th)
    vert = -fw * math.sin(th) + up * math.cos(th)
    u = cam.width / 2 + cam.fx * rt / depth
    v = cam.height / 2 - cam.fx * vert / depth
    return x0 + u * scale, y0 + v * scale


@settings(max_examples=200, deadline=None)
@given(
    w=st.integers(320, 3840),
    aspect=st.floats(1.2, 2.4),
    hfov_s=st.floats(82.0, 120.0),
    pitch=st.floats(-8.0, 4.0),
    u=st.floats(0.0, 1.0),
    v=st.floats(0.0, 1.0),
)
def test_crop_geometry_maps_every_model_pixel_onto_the_source(w, aspect, hfov_s, pitch, u, v) -> None:
    """With equal pitch, any ray the model sees at pixel (u, v) falls in the source at the crop's
    origin + (u, v) · crop/model size: the crop is exactly the model's view, at its aspect."""
    h = max(120, round(w / aspect))
    model = Camera(80.0, pitch, 200, 66)
    src = Camera(hfov_s, pitch, w, h)
    try:
        crop = crop_for(model, src)
    except UsageError:
        # only when the model's band is taller than the source (a very wide, short source)
        assert 66 * src.fx / model.fx > h
        return
    assert (crop.width / crop.height) == pytest.approx(200 / 66, rel=1e-12)
    # the model pixel (u·200, v·66) as a ray, then into the source
    pu, pv = u * 200, v * 66
    rt, vert = (pu - 100) / model.fx, -(pv - 33) / model.fx
    th = math.radians(pitch)
    fw_c, up_c = math.cos(th) - vert * math.sin(th), math.sin(th) + vert * math.cos(th)  # ray in the world
    az = math.atan2(rt, fw_c)
    el = math.atan2(up_c, math.hypot(fw_c, rt))
    sx, sy = _project(src, az, el)
    assert sx == pytest.approx(crop.x + pu * crop.width / 200, abs=1e-6 * w)
    assert sy == pytest.approx(crop.y + pv * crop.height / 66, abs=1e-6 * w)
    # the rounded ROI is within a pixel of the exact crop, and the agent accepts its aspect
    r = crop.roi
    assert abs(r.width - crop.width) <= 0.5 + 1e-9 and abs(r.height - crop.height) <= 0.5 + 1e-9
    assert abs(r.x - crop.x) <= 1.0 and abs(r.y - crop.y) <= 1.0
    if r.height >= 40:
        check_aspect(r, (200, 66))


@settings(max_examples=100, deadline=None)
@given(pitch_m=st.floats(-6.0, 2.0), pitch_s=st.floats(-6.0, 2.0), hfov_s=st.floats(85.0, 110.0))
def test_the_source_horizon_lands_on_the_model_horizon(pitch_m, pitch_s, hfov_s) -> None:
    model, src = Camera(80.0, pitch_m, 200, 66), Camera(hfov_s, pitch_s, 1920, 1080)
    crop = crop_for(model, src)
    _, horizon_src = _project(src, 0.0, 0.0)
    _, horizon_model = _project(model, 0.0, 0.0)
    assert horizon_src == pytest.approx(src.horizon_row, abs=1e-9)
    assert crop.y + horizon_model * crop.height / 66 == pytest.approx(horizon_src, abs=1e-6)


def test_aspect_check_is_a_one_line_usage_error_unless_allowed(tmp_path) -> None:
    parser = cli.argparse.ArgumentParser()
    cli._agent_arguments(parser)
    with pytest.raises(UsageError, match=r"roi: .*aspect 1\.78.*3\.03.*-41%.*--allow-aspect-mismatch") as e:
        cli.settings_from_args(parser.parse_args(["--roi", "0,0,1280,720"]))
    assert "\n" not in str(e.value)
    s = cli.settings_from_args(parser.parse_args(["--roi", "0,0,1280,720", "--allow-aspect-mismatch"]))
    assert s.roi_box == Roi(0, 0, 1280, 720)
    # the docs' 1920x1080 band 0,200,1920,640 is 3.00 against 3.03: within the few percent allowed
    assert cli.settings_from_args(parser.parse_args(["--roi", "0,200,1920,640"])).roi == "0,200,1920,640"
    # another model size changes what matches: 1280x720 is right for a 16:9 input
    s = cli.settings_from_args(parser.parse_args(["--roi", "0,0,1280,720", "--frame-size", "320x180"]))
    assert s.size == (320, 180)
    # as a command: one line, exit 2
    p = subprocess.run(
        [sys.executable, "-m", "launcher.main", "agent", "--roi", "0,0,1280,720", "--frame-source", "none",
         "--no-udp", "--seconds", "0.1"],
        capture_output=True, text=True, timeout=60, cwd=REPO,
    )  # fmt: skip
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and "aspect" in p.stderr


def test_checkpoint_metadata_without_torch() -> None:
    if not SHIPPED.is_file():
        pytest.skip("no shipped checkpoint")
    code = (
        "import json, sys; from capture_agent.calibrate import read_checkpoint_metadata as r; "
        f"m = r({str(SHIPPED)!r}); print(json.dumps({{'m': m, 'torch': 'torch' in sys.modules}}))"
    )
    out = json.loads(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO,
                                    timeout=60, check=True).stdout)  # fmt: skip
    assert out["torch"] is False
    m = out["m"]
    # what torch itself loads (an independent path: torch.load of the same payload)
    from inference_server.models.base import read_checkpoint

    assert m == json.loads(read_checkpoint(SHIPPED)[0]["metadata"])
    cam, notes = model_camera(m)
    # the shipped checkpoint predates the camera keys: the simulator's camera, said so
    assert (cam.hfov_deg, cam.pitch_deg, cam.eye_height_m, cam.width, cam.height) == (80.0, -2.0, 1.0, 200, 66)
    assert len(notes) == 3 and all("not in the checkpoint" in n for n in notes)


def test_not_a_checkpoint_is_a_usage_error(tmp_path) -> None:
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a zip at all")
    with pytest.raises(UsageError, match="not a DeepRacing checkpoint"):
        read_checkpoint_metadata(junk)
    with pytest.raises(UsageError, match="no checkpoint"):
        read_checkpoint_metadata(tmp_path / "missing.pt")


def test_model_camera_from_metadata_keys() -> None:
    cam, notes = model_camera(
        {"image_width": 160, "image_height": 80,
         "extra": {"camera_hfov_deg": 90.0, "camera_pitch_deg": -4.0, "camera_height_m": 1.2}}
    )  # fmt: skip
    assert (cam.hfov_deg, cam.pitch_deg, cam.eye_height_m, cam.width, cam.height, notes) == (
        90.0, -4.0, 1.2, 160, 80, []
    )  # fmt: skip
