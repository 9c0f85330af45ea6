"""Frame sources: the simulator's screen (real shared memory), a video file, an image folder, bad specs."""

from __future__ import annotations

import itertools
import os
import time
import uuid
from pathlib import Path

import cv2
import numpy as np
import pytest
from ca_helpers import ScreenWriter, read_stamp

from capture_agent.resize import FrameProcessor, Roi
from capture_agent.sources import open_source
from protocol.errors import UsageError


def test_sim_screen_source_gets_every_frame_shrunk() -> None:
    inst = uuid.uuid4().hex[:10]
    writer = ScreenWriter(inst, 1280, 720, rate_hz=60)
    src = open_source(f"sim:{inst}", FrameProcessor((200, 66)))
    try:
        writer.start()
        frames = []
        deadline = time.monotonic() + 20
        while len(frames) < 60 and time.monotonic() < deadline:
            f = src.read(1.0)
            if f is not None:
                frames.append(f)
        assert len(frames) == 60
        stamps = [read_stamp(f.image) for f in frames]
        assert stamps == [f.source_index for f in frames]  # the pixels are the frame the counter says
        assert all(f.image.shape == (66, 200, 3) for f in frames)
        # a loaded box may miss frames; each one missed is counted (load-proof: an identity, not a bound)
        assert src.skipped == frames[-1].source_index - frames[0].source_index + 1 - len(frames)
        assert all(b.capture_time_ns > a.capture_time_ns for a, b in itertools.pairwise(frames))
        # a gradient in blue survives the shrink, left dark → right bright
        img = frames[-1].image
        assert img[:, 5, 2].mean() < 20 and img[:, -5, 2].mean() > 230
    finally:
        src.close()
        writer.close()


def test_sim_source_rate_limit() -> None:
    inst = uuid.uuid4().hex[:10]
    writer = ScreenWriter(inst, 320, 180, rate_hz=60).start()
    src = open_source(f"sim:{inst}", FrameProcessor((200, 66)), rate_hz=20)
    try:
        t0 = time.monotonic()
        n = sum(src.read(0.5) is not None for _ in range(20))
        elapsed = time.monotonic() - t0
        assert n == 20
        assert elapsed > 0.8  # 20 frames at ≤ 20 Hz take ≥ ~1 s
    finally:
        src.close()
        writer.close()


def test_sim_source_waits_for_the_simulator_then_times_out_cleanly() -> None:
    src = open_source(f"sim:{uuid.uuid4().hex[:10]}", FrameProcessor((200, 66)))
    assert src.read(0.2) is None
    with pytest.raises(FileNotFoundError, match="is `deepracing sim"):
        src.wait_open(0.1)


def test_sim_source_waits_while_the_simulator_is_still_creating_its_screen() -> None:
    """The agent may attach between the block's creation and its header: that is 'not yet', not a crash."""
    from multiprocessing import shared_memory

    from protocol.shm import screen_name

    inst = uuid.uuid4().hex[:10]
    src = open_source(f"sim:{inst}", FrameProcessor((200, 66)))
    half_made = shared_memory.SharedMemory(name=screen_name(inst), create=True, size=4096)  # no header yet
    writer = None
    try:
        assert src.read(0.2) is None  # waits, no exception
        with pytest.raises(ValueError, match="not a DeepRacing screen"):
            src.wait_open(0.1)  # past its deadline it says what it found
        half_made.close()
        half_made.unlink()
        writer = ScreenWriter(inst, 320, 180, rate_hz=60).start()
        frame = None
        deadline = time.monotonic() + 10
        while frame is None and time.monotonic() < deadline:
            frame = src.read(0.5)
        assert frame is not None and frame.image.shape == (66, 200, 3)
    finally:
        src.close()
        if writer is not None:
            writer.close()


def test_video_source(tmp_path: Path) -> None:
    path = tmp_path / "clip.avi"
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30, (640, 360))
    assert vw.isOpened()
    for i in range(10):
        frame = np.zeros((360, 640, 3), np.uint8)
        frame[:, :, 2] = 25 * i  # red in BGR
        vw.write(frame)
    vw.release()
    src = open_source(f"video:{path}", FrameProcessor((200, 66), Roi(0, 0, 640, 360)), rate_hz=200)
    frames = []
    while not src.eof and len(frames) < 20:
        f = src.read(1.0)
        if f is not None:
            frames.append(f)
    src.close()
    assert len(frames) == 10 and src.eof
    reds = [int(f.image[..., 0].mean()) for f in frames]
    assert reds == sorted(reds) and reds[-1] > 200 and frames[-1].image[..., 2].mean() < 10


def test_image_folder_source(tmp_path: Path) -> None:
    for i in range(4):
        cv2.imwrite(str(tmp_path / f"{i:03d}.png"), np.full((132, 400, 3), 40 * i, np.uint8))
    (tmp_path / "notes.txt").write_text("not an image")
    src = open_source(f"images:{tmp_path}", FrameProcessor((200, 66)), rate_hz=500)
    vals = []
    for _ in range(10):
        f = src.read(0.5)
        if f is None and src.eof:
            break
        if f is not None:
            vals.append(int(f.image.mean()))
    assert vals == [0, 40, 80, 120]


@pytest.mark.parametrize(
    ("spec", "match"),
    [
        ("bogus:1", "is not one of"),
        ("sim:", "instance"),
        ("video:/no/such/file.mp4", "no video file"),
        ("images:/no/such/dir", "no image folder"),
        ("screen:x", "monitor must be a number"),
    ],
)
def test_bad_specs_are_usage_errors(spec: str, match: str) -> None:
    with pytest.raises(UsageError, match=match):
        open_source(spec, FrameProcessor((200, 66)))


@pytest.mark.skipif(bool(os.environ.get("DISPLAY")), reason="this host has a display; the error path needs none")
def test_screen_capture_without_a_display_is_a_clear_error() -> None:
    with pytest.raises(UsageError, match="screen capture is not available"):
        open_source("screen:1", FrameProcessor((200, 66)))


def test_sim_source_follows_a_restarted_simulator() -> None:
    inst = uuid.uuid4().hex[:10]
    first = ScreenWriter(inst, 320, 180, rate_hz=60).start()
    src = open_source(f"sim:{inst}", FrameProcessor((200, 66)))
    try:
        assert src.read(5.0) is not None
        first.close()  # the simulator exits (unlinks its screen) ...
        second = ScreenWriter(inst, 640, 360, rate_hz=60).start()  # ... and a new one starts
        try:
            got = None
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline:
                f = src.read(0.5)
                if f is not None and src.reattached:
                    got = f
                    break
            assert got is not None and src.reattached == 1
            assert got.image.shape == (66, 200, 3) and got.source_index < 200  # the new screen's counter
        finally:
            second.close()
    finally:
        src.close()
