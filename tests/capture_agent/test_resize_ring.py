"""Area-quality fast downscale, ROI parsing, and the image ring buffer."""

from __future__ import annotations

import contextlib
import re
import threading
from collections.abc import Callable, Iterator

import cv2
import numpy as np
import pytest
from hypothesis import example, given
from hypothesis import strategies as st

from capture_agent.resize import AreaResizer, FrameProcessor, Roi
from capture_agent.ring import FrameRing
from protocol.argtypes import parse_size


def _scene(h: int = 720, w: int = 1280) -> np.ndarray:
    """A driver's-view-like test card: gradients, hard edges, text and noise."""
    rng = np.random.default_rng(0)
    y, x = np.mgrid[0:h, 0:w]
    img = np.stack([x * 255 // w, y * 255 // h, ((x + y) % 64) * 4], -1).astype(np.uint8)
    cv2.circle(img, (w // 2, h // 2), h // 4, (255, 255, 255), 5)
    cv2.putText(img, "DeepRacing 42", (w // 10, int(h * 0.8)), cv2.FONT_HERSHEY_SIMPLEX, 3, (0, 0, 255), 6)
    return np.clip(img.astype(int) + rng.integers(-20, 20, img.shape), 0, 255).astype(np.uint8)


@pytest.mark.parametrize(
    "src", [(1280, 720), (1920, 1080), (800, 600), (640, 360), (250, 90), (1279, 719), (2560, 1440)]
)
def test_fast_resize_matches_inter_area(src) -> None:
    img = _scene(src[1], src[0])
    fast = AreaResizer(src, (200, 66))(img)
    ref = cv2.resize(img, (200, 66), interpolation=cv2.INTER_AREA)
    d = np.abs(fast.astype(int) - ref.astype(int))
    assert fast.shape == (66, 200, 3) and fast.dtype == np.uint8
    assert d.mean() < (0.75 if src in ((1280, 720), (1279, 719)) else 1.0), d.mean()
    assert d.max() < 32
    lin = cv2.resize(img, (200, 66), interpolation=cv2.INTER_LINEAR)
    if src[0] >= 800:  # a plain bilinear shrink aliases: the fast path must be far closer to area
        assert d.mean() < 0.1 * np.abs(lin.astype(int) - ref.astype(int)).mean()


def test_plan_for_the_paper_size_uses_fast_paths() -> None:
    r = AreaResizer((1280, 720), (200, 66))
    assert (r.halvings, r.box) == (1, (3, 5))
    assert r.describe() == "halve ×1 → 640x360, box 3x5, bilinear → 200x66"
    assert "no fast plan" in AreaResizer((250, 90), (200, 66)).describe()


@pytest.mark.parametrize("factor", [(3, 5), (2, 2), (6, 6), (5, 3), (18, 6)])
def test_odd_integer_factors_are_inter_area(factor) -> None:
    """Where each area block is a whole, centred box (an odd factor, or a halving), the plan is
    INTER_AREA itself, to the rounding of its stages."""
    img = _scene()
    src = (50 * factor[0], 30 * factor[1])
    small = cv2.resize(img, src, interpolation=cv2.INTER_LINEAR)
    want = cv2.resize(small, (50, 30), interpolation=cv2.INTER_AREA)
    r = AreaResizer(src, (50, 30))
    assert np.abs(r(small).astype(int) - want.astype(int)).max() <= 1, r.describe()


def test_resize_writes_into_out_and_follows_the_image_size() -> None:
    img = _scene()
    r = AreaResizer((1280, 720), (200, 66))
    out = np.zeros((66, 200, 3), np.uint8)
    assert r(img, out) is out and np.array_equal(out, r(img))
    # an image of another size than planned still comes out right (plain INTER_AREA)
    crop = img[:, :1000]
    want = cv2.resize(crop, (200, 66), interpolation=cv2.INTER_AREA)
    assert np.array_equal(r(crop), want)


def test_processor_crops_and_swaps_bgr() -> None:
    img = np.zeros((720, 1280, 3), np.uint8)
    img[360:, :, 2] = 255  # bottom half red in BGR
    p = FrameProcessor((200, 66), Roi(0, 360, 1280, 360))
    out = p(img, bgr=True)
    assert out.shape == (66, 200, 3)
    assert out[..., 0].min() == 255 and out[..., 2].max() == 0  # RGB now: red channel first
    bgra = np.dstack([img, np.full((720, 1280), 255, np.uint8)])
    assert p(bgra).shape == (66, 200, 3)
    with pytest.raises(ValueError, match="does not fit"):
        FrameProcessor((200, 66), Roi(100, 100, 1280, 720))(img)


@given(st.integers(0, 5000), st.integers(0, 5000), st.integers(1, 5000), st.integers(1, 5000))
def test_roi_parse_roundtrip(x, y, w, h) -> None:
    assert Roi.parse(f"{x},{y},{w},{h}") == Roi(x, y, w, h)


_INT = re.compile(r"\s*[+-]?\d+(?:_\d+)*\s*")  # what a decimal integer field may look like (as int() reads it)


def _expected_roi(text: str) -> Roi | None:
    """The grammar by hand: four integer fields split by ',' or 'x'; x, y ≥ 0, width, height > 0."""
    parts = re.split("[,x]", text)
    if len(parts) != 4 or not all(_INT.fullmatch(p) for p in parts):
        return None
    x, y, w, h = (int(p.replace("_", "")) for p in parts)
    return Roi(x, y, w, h) if x >= 0 and y >= 0 and w > 0 and h > 0 else None


def _expected_size(text: str) -> tuple[int, int] | None:
    """WxH (either case of x), each in 1..8192."""
    parts = re.split("[xX]", text)
    if len(parts) != 2 or not all(_INT.fullmatch(p) for p in parts):
        return None
    w, h = (int(p.replace("_", "")) for p in parts)
    return (w, h) if 0 < w <= 8192 and 0 < h <= 8192 else None


_NEAR_ROI = st.from_regex(r"\A ?[+-]?[0-9]{1,5}[,x][0-9]{0,5}[,xX ]-?[0-9]{1,5}(,[0-9]{1,4}){0,2}\Z")
_NEAR_SIZE = st.from_regex(r"\A ?-?[0-9]{0,5}[xX,]?[0-9]{1,5}(x[0-9])?\Z")


@given(st.one_of(st.text(max_size=12), _NEAR_ROI, _NEAR_SIZE))
@example("0,180,1280,420").via("the docs' ROI")
@example(" 1, 2 ,3x4").via("spaces and an x")
@example("200x66").via("the docs' size")
@example("200X66").via("upper case")
@example("0x66").via("zero width")
@example("1,2,3").via("three fields")
def test_roi_and_size_strings_parse_exactly_as_the_grammar_says(s) -> None:
    for fn, expected in ((Roi.parse, _expected_roi(s)), (parse_size, _expected_size(s))):
        if expected is None:
            with pytest.raises(ValueError, match=re.escape(repr(s))):  # the message names the input
                fn(s)
        else:
            assert fn(s) == expected


def test_ring_snapshot_is_last_c_in_order_across_wraparound() -> None:
    ring = FrameRing(5, (2, 3, 3))
    assert ring.snapshot(3) is None and ring.latest() is None
    for i in range(12):
        ring.insert(np.full((2, 3, 3), i, np.uint8), frame_id=i, capture_time_ns=1000 + i, session_time=i / 10)
    snap = ring.snapshot(3)
    assert snap.frame_ids.tolist() == [9, 10, 11]
    assert snap.images[:, 0, 0, 0].tolist() == [9, 10, 11]
    assert snap.capture_time_ns.tolist() == [1009, 1010, 1011]
    np.testing.assert_allclose(snap.session_time, [0.9, 1.0, 1.1])
    assert ring.snapshot().frame_ids.tolist() == [7, 8, 9, 10, 11]
    img, fid, t = ring.latest()
    assert fid == 11 and t == 1011 and img[0, 0, 0] == 11
    with pytest.raises(ValueError):
        ring.snapshot(6)


@contextlib.contextmanager
def _writing(ring: FrameRing, write: Callable[[int], None], first: int) -> Iterator[Callable[[], int]]:
    """``write(i)`` for i = 0, 1, … on a thread (at most 200,000 frames) while the block reads, from
    the moment the ring holds ``first`` frames; yields how many frames were written so far."""
    stop = threading.Event()
    n = {"i": 0}

    def writer() -> None:
        while not stop.is_set() and n["i"] < 200_000:
            write(n["i"])
            n["i"] += 1

    t = threading.Thread(target=writer)
    t.start()
    try:
        while ring.total < first and t.is_alive():
            pass
        yield lambda: n["i"]
    finally:
        stop.set()
        t.join()


def test_ring_snapshots_stay_contiguous_under_a_concurrent_writer() -> None:
    ring = FrameRing(8, (66, 200, 3))
    img = np.zeros((66, 200, 3), np.uint8)

    def write(i: int) -> None:
        img[...] = i % 256
        ring.insert(img, i, i)

    with _writing(ring, write, 4):
        checked = 0
        for _ in range(3000):
            s = ring.snapshot(4)
            if s is None:
                continue
            assert np.all(np.diff(s.frame_ids) == 1)
            assert all(int(s.images[k, 0, 0, 0]) == s.frame_ids[k] % 256 for k in range(4))
            assert all(int(s.images[k, -1, -1, -1]) == s.frame_ids[k] % 256 for k in range(4))
            checked += 1
        assert checked > 100


def test_ring_snapshots_stay_whole_under_a_zero_copy_writer() -> None:
    """The agent's way in: the writer resizes straight into the reserved slot (cv2 releases the GIL,
    so pixels land while a reader copies) and commits; no snapshot may hold a half-written frame."""
    ring = FrameRing(6, (66, 200, 3))
    bigs = [np.full((132, 400, 3), v, np.uint8) for v in range(256)]

    def write(i: int) -> None:
        cv2.resize(bigs[i % 256], (200, 66), dst=ring.reserve(), interpolation=cv2.INTER_AREA)
        ring.commit(i, 1000 + i, i / 60)

    with _writing(ring, write, 6) as written:
        checked = 0
        for k in range(3000):
            s = ring.snapshot(6 if k % 2 else 3)
            assert s is not None
            assert np.all(np.diff(s.frame_ids) == 1)
            assert np.array_equal(s.capture_time_ns, s.frame_ids + 1000)
            assert np.allclose(s.session_time, s.frame_ids / 60)
            for j, fid in enumerate(s.frame_ids):
                assert s.images[j].min() == s.images[j].max() == fid % 256, (j, fid)
            checked += 1
            latest = ring.latest()
            assert latest is not None and latest[0].min() == latest[0].max() == latest[1] % 256
        assert checked == 3000 and written() > 6
