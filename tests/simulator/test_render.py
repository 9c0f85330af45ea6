"""The driver's view: shapes, content, motion between frames, variation, speed."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from simulator.expert import ExpertDriver, drive
from simulator.world import CameraConfig, LookConfig, SimConfig, Simulator


@pytest.fixture(scope="module")
def sim() -> Simulator:
    s = Simulator(SimConfig(track="builtin"), seed=0)
    drive(s, ExpertDriver(s.track, s.config.vehicle), 600)  # 10 s in: on the main straight at speed
    return s


@pytest.mark.parametrize("size", [(1280, 720), (200, 66), (320, 240)])
def test_shapes_and_content(sim, size):
    w, h = size
    img = sim.render(w, h)
    assert img.shape == (h, w, 3) and img.dtype == np.uint8
    colours = np.unique(img.reshape(-1, 3), axis=0)
    assert len(colours) >= 8  # sky, trees, grass, asphalt, lines, barriers, posts, cockpit...
    top = img[: h // 8].reshape(-1, 3).mean(axis=0)
    assert top[2] > top[0] and top[2] > 150  # blue sky at the top
    road = img[int(h * 0.7), w // 3]  # asphalt ahead, left of the nose
    assert abs(int(road[0]) - int(road[1])) < 15 and 40 < road[0] < 110  # grey


def test_default_size_is_1280x720(sim):
    assert sim.render().shape == (720, 1280, 3)


def test_motion_shows_between_frames(sim):
    a = sim.render(200, 66).astype(int)
    sim.step(0.0, 1.0, 0.0)
    b = sim.render(200, 66).astype(int)
    changed = np.mean(np.any(a != b, axis=2))
    assert changed > 0.01  # roadside things moved by one 60 Hz frame at speed


def test_right_limit_is_drawn_on_the_right():
    """2 m from the right limit on a straight: its white line is just right of centre, the left
    line is out of view, and left of centre is asphalt."""
    s = Simulator(SimConfig(track="builtin", look=LookConfig(show_cockpit=False)), seed=0)
    tr = s.track
    i = int(np.argmin(np.abs(tr.raceline_progress - 200.0)))
    rl_lat = float(tr.lateral_offset(tr.raceline.xy[i : i + 1])[0])
    s.reset(progress=200.0, lateral=-(tr.w_right[200] - 2.0) - rl_lat, speed=30.0)
    assert tr.lateral_offset(s.state.xz[None])[0] == pytest.approx(-(tr.w_right[200] - 2.0), abs=0.2)
    img = s.render(640, 360)
    row = img[205].astype(int)  # ≈ 10 m ahead
    white = np.nonzero(np.all(row > 215, axis=1))[0]
    assert len(white) and white.min() > 320 and white.min() < 420  # the right line, ≈ 2 m right at 10 m
    left = row[:300]
    assert np.all(np.abs(left[:, 0] - left[:, 1]) < 15)  # grey asphalt all the way on the left


@pytest.mark.parametrize("ahead_m", [15.0, 25.0, 40.0])
def test_ground_points_in_the_ego_frame_project_where_the_renderer_draws_them(sim, ahead_m):
    """The ego frame of the labels (x forward, y left, origin the car) meets the image where the renderer
    draws that ground: the track's limits ``ahead_m`` on land on the white limit lines, its centre on
    asphalt, in the order left, centre, right. A path drawn with it shows what the model was looking at."""
    st, tr = sim.state, sim.track
    f = st.forward[[0, 2]]
    axes = np.stack([f, [f[1], -f[0]]], 1)  # world (x, z) → ego (forward, left), as training.dagger's labels
    i = tr.centre.index(st.lap_distance + ahead_m)
    ego = (np.stack([tr.left_limit[i], tr.centre.xy[i], tr.right_limit[i]]) - st.xz) @ axes
    uv, visible = sim.project_ground(ego, 640, 360)
    img = sim.render(640, 360)
    assert visible.all()
    assert uv[0, 0] < uv[1, 0] < uv[2, 0]
    left, centre, right = (img[round(v), round(u)].astype(int) for u, v in uv)
    assert left.min() > 200 and right.min() > 200  # the white lines
    assert centre.max() < 110 and np.ptp(centre) < 15  # grey asphalt


def test_supersampling_blends_what_is_thinner_than_a_pixel():
    """``camera.supersample = 3`` is the 3× render averaged over each 3×3 block (a capture agent's area downscale):
    the limit lines far ahead, a fraction of a pixel wide at the model's size, come out between asphalt and
    white, where the plain render fills a whole pixel with white."""
    views = {}
    for k in (1, 3):
        s = Simulator(SimConfig(track="builtin", camera=CameraConfig(supersample=k)), seed=0)
        drive(s, ExpertDriver(s.track, s.config.vehicle), 600)
        views[k] = (s, s.render(200, 66))
    s, aa = views[3]
    assert aa.shape == (66, 200, 3) and aa.dtype == np.uint8
    big = s._renderer(600, 198).render(s.state).astype(float)
    block_mean = big.reshape(66, 3, 200, 3, 3).mean(axis=(1, 3))
    assert np.abs(aa - block_mean).max() <= 1.0  # area averaging, up to rounding
    st, tr = s.state, s.track
    f = st.forward[[0, 2]]
    axes = np.stack([f, [f[1], -f[0]]], 1)
    for ahead_m in (120.0, 200.0):
        i = tr.centre.index(st.lap_distance + ahead_m)
        ego = (np.stack([tr.left_limit[i], tr.right_limit[i]]) - st.xz) @ axes
        for u, v in s.project_ground(ego, 200, 66)[0]:
            r, c = round(v), round(u)
            brightest = {
                k: img[r - 1 : r + 2, c - 1 : c + 2].astype(int).mean(axis=2).max() for k, (_, img) in views.items()
            }
            assert brightest[1] > 225  # a whole white pixel
            assert 100 < brightest[3] < 215  # blended: brighter than asphalt (≈ 71), darker than the line


def test_the_projection_is_a_pinhole_over_the_ground(sim):
    """Straight ahead is the middle column, farther rises toward the horizon, left is left, and what is
    behind the eye is not visible."""
    uv, visible = sim.project_ground(np.array([[10.0, 0.0], [40.0, 0.0], [40.0, 5.0], [-5.0, 0.0]]), 640, 360)
    assert uv[0, 0] == pytest.approx(320.0) and uv[1, 0] == pytest.approx(320.0)
    horizon = 180 + 320 / math.tan(math.radians(40)) * math.tan(math.radians(-2))  # 80° wide, 2° down
    assert horizon < uv[1, 1] < uv[0, 1]  # nearer is lower
    assert uv[2, 0] < 320.0
    assert visible.tolist() == [True, True, True, False]


def test_look_variation_is_seeded():
    cfg = SimConfig(track="builtin", look=LookConfig(colour_jitter=0.2, brightness=0.8))
    a = Simulator(cfg, seed=1).render(200, 66)
    b = Simulator(cfg, seed=1).render(200, 66)
    c = Simulator(cfg, seed=2).render(200, 66)
    plain = Simulator(SimConfig(track="builtin"), seed=1).render(200, 66)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    assert a.mean() < plain.mean()  # darker


def test_model_size_render_fits_a_60hz_frame_with_room_to_spare(sim):
    """The model-size fast path renders well inside one 60 Hz frame (16.7 ms). The best of 30 renders
    is judged, not the mean, so that load (which only adds preemptions) cannot fail it: ≈ 3 ms on the
    shared 2-core box, a margin of 5×. benchmarks/bench_sim.py measures the per-frame cost itself."""
    sim.render(200, 66)  # build the renderer outside the timing
    best = float("inf")
    for _ in range(30):
        t0 = time.perf_counter()
        sim.render(200, 66)
        best = min(best, time.perf_counter() - t0)
    print(f"render 200x66: best {best * 1e3:.2f} ms")
    assert best < 1 / 60
