"""Varied looks: the plain look unchanged, seeded and varied looks, surfaces still told apart,
any LookConfig renders, and the --looks flags of ``deepracing sim`` and ``collect``.

Surface masks come from inverting the pinhole camera here (pixel → ground point → lateral offset
from the track's own limits), not from the renderer's polygons."""

from __future__ import annotations

import hashlib
import json
import math
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from simulator.looks import look_metadata, session_look, varied_look
from simulator.render import PALETTE, LookConfig, Renderer
from simulator.track import load_track
from simulator.world import SimConfig, Simulator

REPO = Path(__file__).resolve().parents[2]

# sha256 of frames rendered by the renderer before varied looks existed (commit 4cf2bee), plain look,
# seed 3, reset(progress=500, lateral=1, speed=40). OpenCV's rasteriser is exact integer arithmetic, so
# these hold across machines for one OpenCV version.
PLAIN_SHA256 = {
    (200, 66): "49d6696d06ee24f7b12e85a888e5aed365c52a14e74a3d652533cdeb47e10456",
    (640, 360): "cd7bc12310639925fc746f28f2f14c583687ad669a1d9f720b090c1fe5aaeb02",
}
OFF = {"haze": 0.0, "sun_strength": 0.0, "cars": 0, "asphalt_patches": 0.0, "ground_grain": 0.0}


def _sim(look: LookConfig, seed: int = 3, progress: float = 500.0, lateral: float = 1.0) -> Simulator:
    s = Simulator(SimConfig(track="builtin", look=look), seed=seed)
    s.reset(progress=progress, lateral=lateral, speed=40.0)
    return s


def _ground_lateral(sim: Simulator, w: int, h: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per pixel: lateral offset (m, +left) of the ground point seen, its forward distance, and the
    track's (left, right) widths there. Inverse of the renderer's pinhole model (CameraConfig)."""
    cam = sim.config.camera
    st_ = sim.state
    fx = (w / 2) / math.tan(math.radians(cam.fov_deg) / 2)
    v, u = np.mgrid[0:h, 0:w].astype(float)
    a, b = (h / 2 - v) / fx, (u - w / 2) / fx
    th = math.radians(cam.pitch_deg)
    den = math.sin(th) + a * math.cos(th)
    ground = den < -1e-6
    depth = np.where(ground, -cam.height_m / np.where(ground, den, -1.0), 0.0)
    fw = depth * (math.cos(th) - a * math.sin(th))
    rt = depth * b
    f = np.array([math.cos(st_.yaw), math.sin(st_.yaw)])
    r = np.array([-math.sin(st_.yaw), math.cos(st_.yaw)])
    eye = st_.xz + f * cam.forward_m
    pts = eye + fw[..., None] * f + rt[..., None] * r
    tr = sim.track
    flat = pts.reshape(-1, 2)
    lat = tr.lateral_offset(flat).reshape(h, w)
    _, _, idx = tr.centre.project(flat)
    wl, wr = tr.w_left[idx].reshape(h, w), tr.w_right[idx].reshape(h, w)
    return np.where(ground, lat, np.nan), np.where(ground, fw, np.inf), np.stack([wl, wr])


def _masks(sim: Simulator, w: int, h: int) -> tuple[np.ndarray, np.ndarray]:
    """Asphalt (0.7 m inside the limits: clear of lines and kerbs) 3–40 m ahead and grass (between the
    run-off, 9 m outside a limit, and the barrier at 11 m) 3–30 m ahead."""
    lat, fw, (wl, wr) = _ground_lateral(sim, w, h)
    asphalt = (fw > 3.0) & (fw < 40.0) & (lat < wl - 0.7) & (lat > -wr + 0.7)
    band = ((lat > wl + 9.4) & (lat < wl + 10.6)) | ((lat < -wr - 9.4) & (lat > -wr - 10.6))
    grass = (fw > 3.0) & (fw < 30.0) & band
    return asphalt, grass


def test_plain_look_is_byte_identical_to_before():
    for size, digest in PLAIN_SHA256.items():
        img = _sim(LookConfig()).render(*size)
        assert hashlib.sha256(img.tobytes()).hexdigest() == digest, size


def test_varied_machinery_with_everything_off_draws_the_plain_look():
    """The plain palette given explicitly, default stripes/panels, effects off: the same pixels."""
    look = LookConfig(palette=dict(PALETTE), kerb_stripe_m=4.0, kerb_width_m=1.3, ad_panel_m=12.0, **OFF)
    assert np.array_equal(_sim(look).render(320, 180), _sim(LookConfig()).render(320, 180))


def test_same_seed_same_look_and_frame():
    assert varied_look(11) == varied_look(11)
    a = _sim(varied_look(11), seed=5).render(200, 66)
    b = _sim(varied_look(11), seed=5).render(200, 66)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, _sim(varied_look(12), seed=5).render(200, 66))


def test_asphalt_colour_is_the_looks_asphalt_and_varies_by_seed():
    """With lighting, haze, grain and patches off, the median asphalt pixel is the look's asphalt colour
    times its brightness (truncated to integers); six seeds give six distinct asphalts."""
    w, h = 320, 180
    medians = []
    for seed in range(6):
        look = varied_look(seed).model_copy(update={**OFF, "show_cockpit": False})
        sim = _sim(look)
        asphalt, _ = _masks(sim, w, h)
        assert asphalt.sum() > 2000
        px = sim.render(w, h)[asphalt].astype(float)
        med = np.median(px, axis=0)
        expected = np.clip(np.asarray(look.palette["asphalt"]) * look.brightness, 0, 255)
        assert np.all(np.abs(med - expected) <= 1.0), (seed, med, expected)
        medians.append(med)
    d = [np.linalg.norm(medians[i] - medians[j]) for i in range(6) for j in range(i)]
    assert min(d) > 1.0 and np.median(d) > 10.0


def _textured_share(img: np.ndarray, mask: np.ndarray) -> float:
    """Share of the masked pixels more than 2 levels (any channel) from their median colour."""
    px = img[mask].astype(float)
    return float(np.mean(np.abs(px - np.median(px, axis=0)).max(axis=1) > 2))


def test_texture_statistics_differ_from_the_plain_look():
    w, h = 320, 180
    plain = _sim(LookConfig(show_cockpit=False))
    asphalt, _ = _masks(plain, w, h)
    assert _textured_share(plain.render(w, h), asphalt) < 0.01  # one flat colour
    shares = []
    for seed in range(6):
        img = _sim(varied_look(seed).model_copy(update={"cars": 0, "show_cockpit": False})).render(w, h)
        shares.append(_textured_share(img, asphalt))
    assert min(shares) > 0.05, shares
    assert len({round(s, 3) for s in shares}) == 6


@pytest.mark.parametrize("progress", [300.0, 1500.0, 2800.0])
def test_track_and_grass_stay_distinguishable_over_20_seeds(progress):
    """Median colours of asphalt and grass (the masks from the camera model) at least 25 apart (RGB
    distance; the plain look: 63) in every seed's look, lighting and haze included."""
    w, h = 640, 360
    for seed in range(20):
        look = varied_look(seed).model_copy(update={"cars": 0, "show_cockpit": False})
        sim = _sim(look, progress=progress, lateral=0.0)
        asphalt, grass = _masks(sim, w, h)
        assert asphalt.sum() > 2000 and grass.sum() > 150, (seed, asphalt.sum(), grass.sum())
        img = sim.render(w, h).astype(float)
        a, g = np.median(img[asphalt], axis=0), np.median(img[grass], axis=0)
        assert np.linalg.norm(a - g) > 25.0, (seed, a, g)


def test_kerbs_and_lines_contrast_with_the_asphalt_over_20_seeds():
    for seed in range(20):
        look = varied_look(seed)
        asphalt = np.asarray(look.palette["asphalt"], float)
        kerb = max(np.linalg.norm(np.asarray(look.palette[k], float) - asphalt) for k in ("kerb_red", "kerb_white"))
        assert kerb > 80.0, seed
        assert np.linalg.norm(np.asarray(look.palette["line"], float) - asphalt) > 150.0, seed


_TRACK = load_track("builtin")
_rgb = st.tuples(*[st.integers(0, 255)] * 3)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    look=st.builds(
        LookConfig,
        brightness=st.floats(0.05, 3.0),
        colour_jitter=st.floats(0.0, 0.5),
        sky_rgb=_rgb,
        show_cockpit=st.booleans(),
        palette=st.dictionaries(st.sampled_from([*sorted(PALETTE), "asphalt_patch", "car_0"]), _rgb, max_size=4),
        sky_horizon_rgb=st.none() | _rgb,
        kerb_stripe_m=st.floats(0.25, 50.0),
        kerb_width_m=st.floats(0.01, 3.0),
        ad_panel_m=st.floats(0.6, 100.0),
        asphalt_patches=st.floats(0.0, 1.0),
        grass_stripe_m=st.just(0.0) | st.floats(0.5, 50.0),
        ground_grain=st.floats(0.0, 0.4),
        grain_m=st.floats(0.06, 10.0),
        sun_azimuth_deg=st.floats(-720.0, 720.0),
        sun_strength=st.floats(0.0, 1.0),
        haze=st.floats(0.0, 0.9),
        haze_rgb=_rgb,
        cars=st.integers(0, 8),
    ),
    size=st.sampled_from([(200, 66), (64, 32), (97, 41), (2, 2)]),
    seed=st.integers(0, 2**31 - 1),
    progress=st.floats(0.0, 3900.0),
)
def test_any_look_renders_a_uint8_frame_of_the_right_size(look, size, seed, progress):
    s = Simulator(SimConfig(track="builtin", look=look), seed=seed, track=_TRACK)
    s.reset(progress=progress, lateral=0.0, speed=30.0)
    img = s.render(*size)
    assert img.shape == (size[1], size[0], 3) and img.dtype == np.uint8


def test_renderer_reused_into_an_out_buffer_matches():
    look = varied_look(4)
    s = _sim(look)
    r = Renderer(s.track, s.config.camera.model_copy(update={"width": 200, "height": 66}), look, seed=3)
    out = np.zeros((66, 200, 3), np.uint8)
    r.render(s.state, out=out)
    assert np.array_equal(out, s.render(200, 66))


def test_session_look_and_metadata_round_trip():
    plain = session_look("plain", 9, brightness=0.9, colour_jitter=0.15)
    assert plain == LookConfig(brightness=0.9, colour_jitter=0.15)
    varied = session_look("varied", 9, brightness=0.9, colour_jitter=0.15)
    assert varied == varied_look(9, brightness=0.9, colour_jitter=0.15)
    meta = look_metadata("varied", varied)
    assert meta["looks"] == "varied" and LookConfig(**json.loads(meta["look"])) == varied
    with pytest.raises(ValueError, match="plain, varied"):
        session_look("fancy", 0)


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "launcher.main", *args], cwd=REPO, capture_output=True, text=True, timeout=180
    )


def test_sim_looks_flag_writes_varied_snapshots(tmp_path):
    shots = {}
    for name, extra in (("plain", []), ("v3", ["--looks", "varied", "--look-seed", "3"]), ("v3b", ["--looks", "varied", "--look-seed", "3"]), ("v4", ["--looks", "varied", "--look-seed", "4"])):  # fmt: skip
        p = _run("sim", "--no-progress", "--max-time", "1", "--snapshot", str(tmp_path / name), *extra)
        assert p.returncode == 0, p.stderr
        shots[name] = cv2.imread(str(tmp_path / name / "view_200x66.png"))
        assert shots[name].shape == (66, 200, 3)
    assert np.array_equal(shots["v3"], shots["v3b"])
    assert not np.array_equal(shots["v3"], shots["plain"]) and not np.array_equal(shots["v3"], shots["v4"])
    for bad, needle in ((["--looks", "sunny"], "--looks"), (["--look-seed", "3"], "--looks varied")):
        p = _run("sim", "--no-progress", "--max-time", "1", *bad)
        assert p.returncode == 2 and needle in p.stderr and "Traceback" not in p.stderr, p.stderr
        assert len(p.stderr.strip().splitlines()) <= 2


def test_collect_varied_records_its_look(tmp_path):
    from protocol.recording import Recording
    from training.collect import CollectConfig, collect

    cfg = CollectConfig(out=tmp_path, sessions=2, seconds=0.5, perturb_every_s=0, looks="varied", progress=False)
    out = collect(cfg)
    looks = []
    for s in out["sessions"]:
        meta = Recording(s["path"]).metadata
        assert meta["looks"] == "varied" and s["looks"] == "varied"
        look = LookConfig(**json.loads(meta["look"]))
        assert look == varied_look(s["sim_seed"], brightness=s["brightness"], colour_jitter=0.15)
        looks.append(look)
    assert looks[0] != looks[1]
    plain = collect(cfg.model_copy(update={"out": tmp_path / "plain", "looks": "plain", "sessions": 1}))
    meta = Recording(plain["sessions"][0]["path"]).metadata
    assert meta["looks"] == "plain"
    s0 = plain["sessions"][0]
    assert LookConfig(**json.loads(meta["look"])) == LookConfig(brightness=s0["brightness"], colour_jitter=0.15)


SHIPPED = REPO / "inference_server" / "checkpoints" / "bezier_no3d.pt"


@pytest.mark.skipif(not SHIPPED.is_file(), reason="shipped checkpoint missing")
def test_dagger_varied_frames_show_the_recorded_look(tmp_path):
    """Each session's look is in the manifest, and the session's first frame is that look rendered
    from the session's start (a simulator rebuilt here from the recorded parameters)."""
    from training.dagger import DaggerConfig, dagger
    from training.dataset import LabelledDataset

    cfg = DaggerConfig(checkpoint=SHIPPED, out=tmp_path / "dg", sessions=2, seconds=0.2, looks="varied", progress=False)
    manifest = dagger(cfg)
    ds = LabelledDataset.open(tmp_path / "dg")
    first = 0
    for row, n in zip(manifest["recording_metadata"], manifest["recording_frames"], strict=True):
        assert row["looks"] == "varied"
        look = LookConfig(**json.loads(row["look"]))
        assert look == varied_look(row["sim_seed"], brightness=row["brightness"], colour_jitter=0.15)
        sim = Simulator(SimConfig(look=look, frame_rate=manifest["frame_rate_hz"]), seed=row["sim_seed"])
        sim.reset(progress=row["start_fraction"] * sim.track.length, speed=None)
        frame = np.asarray(ds.frames[first])
        assert np.array_equal(frame, sim.render(frame.shape[1], frame.shape[0]))
        first += n
