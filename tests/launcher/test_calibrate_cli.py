"""``deepracing calibrate`` for real: a video file and the simulator's screen as sources, the PNG read
back and checked, and the crop checked against our own renderer's two resolutions."""

from __future__ import annotations

import json
import subprocess
import sys
import uuid
from pathlib import Path

import cv2
import numpy as np
import pytest

from capture_agent.calibrate import CROP_COLOUR, SIM_CAMERA, Camera, crop_for, model_camera
from capture_agent.resize import FrameProcessor, Roi

REPO = Path(__file__).resolve().parents[2]


def _calibrate(*args: str, timeout: float = 90) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "launcher.main", "calibrate", *args],
        cwd=REPO, capture_output=True, text=True, timeout=timeout,
    )  # fmt: skip


def _video(path: Path, w: int, h: int, frames: int = 8) -> np.ndarray:
    """An MJPG video of a test card (colour ramps, a grey ground); returns its first frame as decoded."""
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30, (w, h))
    assert out.isOpened()
    y, x = np.mgrid[0:h, 0:w]
    for i in range(frames):
        img = np.zeros((h, w, 3), np.uint8)
        img[..., 0] = (x * 200 // w + i).astype(np.uint8)
        img[..., 1] = (y * 200 // h).astype(np.uint8)
        img[h // 2 :, :, 2] = 90
        out.write(img)
    out.release()
    cap = cv2.VideoCapture(str(path))
    ok, bgr = cap.read()
    cap.release()
    assert ok
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _check_crop_drawn(png: np.ndarray, source: np.ndarray, roi: Roi, t: int) -> None:
    """The crop's border is CROP_COLOUR exactly where computed; inside and outside it the frame is untouched."""
    colour = np.array(CROP_COLOUR, np.uint8)
    x0, y0, x1, y1 = roi.x, roi.y, roi.x + roi.width, roi.y + roi.height
    border = np.zeros(source.shape[:2], bool)
    border[y0:y1, x0:x1] = True
    border[y0 + t : y1 - t, x0 + t : x1 - t] = False
    region = png[: source.shape[0], : source.shape[1]]
    assert (region[border] == colour).all()
    # everything else is the source frame as decoded (the PNG is lossless)
    assert np.array_equal(region[~border], source[~border])


def test_calibrate_on_a_video_file(tmp_path) -> None:
    video = tmp_path / "game.avi"
    first = _video(video, 1920, 1080)
    out = tmp_path / "cal.png"
    # a 100° source camera whose horizon is on row 500: the hand calculation of test_calibrate.py
    r = _calibrate("--frame-source", f"video:{video}", "--source-hfov-deg", "100", "--source-horizon-row", "500",
                   "--out", str(out))  # fmt: skip
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["roi"] == "284,305,1352,446"
    assert summary["agent_flags"].endswith("--roi 284,305,1352,446")
    assert "not in the checkpoint" in r.stderr  # the shipped checkpoint has no camera keys: said so
    png = cv2.cvtColor(cv2.imread(str(out), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    lay = summary["layout"]
    assert png.shape[0] == 1080 and png.shape[1] == lay["model_input"][0] + lay["model_input"][2] + 16
    roi = Roi(284, 305, 1352, 446)
    _check_crop_drawn(png, first, roi, lay["crop_thickness"])
    # the model-input panel is the agent's own crop + resize of that frame, shown ×3
    px, py, pw, ph = lay["model_input"]
    expect = FrameProcessor((200, 66), roi)(first)
    shown = png[py : py + ph, px : px + pw][1::3, 1::3]
    assert shown.shape == expect.shape and np.abs(shown.astype(int) - expect).max() == 0
    # and the training view panel is there (the simulator, rendered through the model's camera)
    tx, ty, tw, th = lay["training_view"]
    view = png[ty : ty + th, tx : tx + tw]
    assert view.std() > 10


def test_calibrate_refuses_a_source_narrower_than_the_model(tmp_path) -> None:
    video = tmp_path / "narrow.avi"
    _video(video, 640, 360, frames=2)
    r = _calibrate("--frame-source", f"video:{video}", "--source-hfov-deg", "60", "--out", str(tmp_path / "x.png"))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "widen" in r.stderr
    assert not (tmp_path / "x.png").exists()


def test_calibrate_on_the_simulator_screen(tmp_path) -> None:
    inst = uuid.uuid4().hex[:12]
    sim = subprocess.Popen(
        [sys.executable, "-m", "launcher.main", "sim", "--no-progress", "--realtime", "--max-time", "60",
         "--screen", inst, "--screen-size", "640x360"],
        cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    out = tmp_path / "sim.png"
    try:
        r = _calibrate("--frame-source", f"sim:{inst}", "--out", str(out), "--timeout", "45")
    finally:
        sim.terminate()
        sim.wait(20)
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    # the simulator's own camera on both sides: full width, 640·66/200 = 211.2 rows centred on row 180
    assert s["roi"] == "0,74,640,211" and s["source"]["width"] == 640 and s["source"]["height"] == 360
    png = cv2.cvtColor(cv2.imread(str(out), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    t = s["layout"]["crop_thickness"]
    assert png.shape[0] >= 360
    region = png[:360, :640]
    assert (region[74 : 74 + t, :] == CROP_COLOUR).all() and (region[74 + 211 - t : 74 + 211, :] == CROP_COLOUR).all()
    assert not (region[73, :] == CROP_COLOUR).all(axis=-1).any()  # the row above the crop is the frame's
    assert not (region[74 + 211, :] == CROP_COLOUR).all(axis=-1).any()


def test_the_crop_of_a_large_render_is_the_models_native_render() -> None:
    """Our renderer at 1280x720 cropped by crop_for and shrunk by the agent ≈ the same state rendered at
    200x66 (what training collected): the best of the crops shifted row by row is within 4 rows of ours,
    and ours beats crops 8 rows off, a crop 10 % smaller, and the frame squeezed whole.

    Why not exact: the renderer puts its principal point on pixel index (w/2, h/2), half a pixel below
    and right of the continuous centre that crop_for assumes (a real game's), so at a 6.4× shrink the
    rows that match best are (6.4 − 1) · 0.5 ≈ 2.7 above ours, and the two resolutions sample the track
    differently (≈ 7–10 grey levels of mean difference at the best crop, measured)."""
    from simulator.world import CameraConfig, SimConfig, Simulator

    cam = CameraConfig()
    assert {"camera_hfov_deg": cam.fov_deg, "camera_pitch_deg": cam.pitch_deg, "camera_height_m": cam.height_m} == (
        SIM_CAMERA
    )  # the agent's copy of the simulator's camera
    crop = crop_for(Camera(cam.fov_deg, cam.pitch_deg, 200, 66), Camera(cam.fov_deg, cam.pitch_deg, 1280, 720))
    r = crop.roi
    sim = Simulator(SimConfig(), seed=3)
    for progress in (50.0, 400.0, 900.0):
        sim.reset(progress=progress)
        big, small = sim.render(1280, 720), sim.render(200, 66).astype(int)

        def diff(roi: Roi | None, big=big, small=small) -> float:
            return float(np.abs(FrameProcessor((200, 66), roi)(big).astype(int) - small).mean())

        shifted = {dy: diff(Roi(r.x, r.y + dy, r.width, r.height)) for dy in range(-8, 9)}
        best = min(shifted, key=shifted.__getitem__)
        assert -4 <= best <= 0, (progress, shifted)
        mine = shifted[0]
        assert mine < 12.0 and shifted[-8] > mine + 0.5 and shifted[8] > mine + 0.5, (progress, shifted)
        assert diff(Roi(64, 360 - 190, 1152, 380)) > mine + 0.5 and diff(None) > mine + 0.5


@pytest.mark.parametrize("args", [("--source-hfov-deg", "0"), ("--frame-source", "bogus:1")])
def test_calibrate_user_mistakes_are_one_line(tmp_path, args) -> None:
    r = _calibrate(*args, "--out", str(tmp_path / "x.png"), "--timeout", "2")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_calibrate_shows_a_reference_training_view(tmp_path) -> None:
    video = tmp_path / "v.avi"
    _video(video, 640, 360, frames=2)
    ref = np.zeros((66, 200, 3), np.uint8)
    ref[:, :100] = (10, 200, 30)  # RGB: green left half, blue right half
    ref[:, 100:] = (20, 40, 220)
    cv2.imwrite(str(tmp_path / "ref.png"), cv2.cvtColor(ref, cv2.COLOR_RGB2BGR))
    out = tmp_path / "cal.png"
    r = _calibrate("--frame-source", f"video:{video}", "--reference", str(tmp_path / "ref.png"), "--out", str(out))
    assert r.returncode == 0, r.stderr
    tx, ty, tw, th = json.loads(r.stdout)["layout"]["training_view"]
    png = cv2.cvtColor(cv2.imread(str(out), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    assert np.array_equal(png[ty : ty + th, tx : tx + tw][1::3, 1::3], ref)
    bad = _calibrate("--frame-source", f"video:{video}", "--reference", str(tmp_path / "none.png"),
                     "--out", str(tmp_path / "x.png"))  # fmt: skip
    assert bad.returncode == 2 and "no reference image" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
    (tmp_path / "junk.png").write_bytes(b"not an image")
    bad = _calibrate("--frame-source", f"video:{video}", "--reference", str(tmp_path / "junk.png"),
                     "--out", str(tmp_path / "x.png"))  # fmt: skip
    assert bad.returncode == 2 and "cannot read" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1


_BLOCKED_RUN = """
import json, sys
from importlib.abc import MetaPathFinder
BLOCKED = json.loads(sys.argv[1])
class Block(MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if any(name == b or name.startswith(b + ".") for b in BLOCKED):
            raise ImportError(f"blocked: {name}")
sys.meta_path.insert(0, Block())
from launcher.main import main
sys.exit(main(sys.argv[2:]))
"""


def test_calibrate_runs_without_torch_or_posix_only_modules(tmp_path) -> None:
    """As on the Windows game host: no torch, none of the POSIX-only modules (simulator included: its
    renderer draws the training view)."""
    video = tmp_path / "v.avi"
    _video(video, 640, 360, frames=2)
    blocked = ["torch", "fcntl", "resource", "termios", "pty", "grp", "pwd", "_posixshmem",
               "multiprocessing.resource_tracker", "protocol.shm"]  # fmt: skip
    r = subprocess.run(
        [sys.executable, "-c", _BLOCKED_RUN, json.dumps(blocked), "calibrate", "--frame-source", f"video:{video}",
         "--out", str(tmp_path / "c.png")],
        cwd=REPO, capture_output=True, text=True, timeout=90,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["roi"] == "0,74,640,211" and (tmp_path / "c.png").is_file()


def test_the_training_view_is_rendered_as_the_checkpoints_data_was() -> None:
    """A supersampled checkpoint's training view is the area-downscaled render it learnt, not the plain one."""
    from launcher.calibrate import training_view
    from simulator.world import CameraConfig, SimConfig, Simulator

    cam, _ = model_camera({"extra": {"camera_supersample": 3}})
    view = training_view(cam, supersample=3)
    sim = Simulator(SimConfig(camera=CameraConfig(width=200, height=66, supersample=3)), seed=0)
    sim.reset(progress=120.0)
    assert view.shape == (66, 200, 3) and np.array_equal(view, sim.render(200, 66))
    assert not np.array_equal(view, training_view(cam))
