"""MCAP recordings: every message accounted for, schemas Foxglove understands, and a file cut by
SIGKILL still readable up to its last chunk."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from mcap.reader import make_reader

from protocol.messages import Command, FrameMeta, Telemetry
from protocol.recording import (
    RecordingWriter,
    datagram_wire,
    open_recording,
    parse_datagram_wire,
)


def _frame(i: int, h: int = 66, w: int = 200) -> np.ndarray:
    rng = np.random.default_rng(i)
    return rng.integers(0, 255, (h, w, 3), dtype=np.uint8)


def test_roundtrip_every_frame_and_datagram_accounted_for(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    n = 120
    t0 = 10**12
    sent_frames, sent_dgrams = {}, []
    with RecordingWriter(path, car_id="3", metadata={"track": "builtin"}) as w:
        for i in range(n):
            img = _frame(i)
            t = t0 + i * 16_666_667
            meta = FrameMeta(car_id="3", frame_id=i, capture_time_ns=t, session_time=i / 60, width=200, height=66)
            assert w.write_frame(meta, img)
            sent_frames[i] = img
            payload = os.urandom(100 + i)
            sent_dgrams.append((t + 1000, payload))
            assert w.write_datagram(t + 1000, payload)
            w.write_telemetry(Telemetry(car_id="3", receive_time_ns=t + 1000, session_time=i / 60, speed=float(i)))
            w.write_command(Command(car_id="3", sequence=i, steer=-0.5, throttle=0.25, brake=0.0), log_time_ns=t + 5)
    stats = w.stats
    assert stats["frame"].written == n and stats.dropped == 0

    rec = open_recording(path)
    assert rec.metadata["track"] == "builtin" and rec.metadata["car_id"] == "3"
    assert rec.stats["frame.written"] == str(n)
    frames = list(rec.frames())
    assert rec.complete
    assert [m.frame_id for m, _ in frames] == list(range(n))
    for meta, img in frames:
        assert meta.session_time == pytest.approx(meta.frame_id / 60)
        np.testing.assert_array_equal(img, sent_frames[meta.frame_id])
    assert list(rec.datagrams()) == sent_dgrams
    tel = list(rec.telemetry())
    assert [t.speed for t in tel] == [float(i) for i in range(n)]
    cmds = list(rec.commands())
    assert [c.sequence for c in cmds] == list(range(n))

    # the mcap library's own (seeking, summary-based) reader agrees
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        counts = {summary.channels[cid].topic: c for cid, c in summary.statistics.channel_message_counts.items()}
        schemas = {
            summary.channels[cid].topic: summary.schemas[summary.channels[cid].schema_id] for cid in summary.channels
        }
    assert counts["/deepracing/3/frame"] == n
    assert counts["/deepracing/3/telemetry/raw"] == n
    assert counts["/deepracing/3/telemetry"] == n
    assert counts["/deepracing/3/command"] == n
    assert schemas["/deepracing/3/frame"].name == "foxglove.RawImage"
    assert schemas["/deepracing/3/frame"].encoding == "protobuf"
    assert schemas["/deepracing/3/telemetry"].encoding == "jsonschema"
    assert "session_time" in json.loads(schemas["/deepracing/3/telemetry"].data)["properties"]
    assert schemas["/deepracing/3/telemetry/raw"].name == "deepracing.RawDatagram"


def test_jpeg_frames_are_compressed_images(tmp_path: Path) -> None:
    path = tmp_path / "j.mcap"
    img = np.zeros((66, 200, 3), np.uint8)
    img[:, :100] = (255, 0, 0)  # red left half (RGB)
    ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    with RecordingWriter(path) as w:
        for i in range(5):
            w.write_frame(
                FrameMeta(frame_id=i, capture_time_ns=i + 1, width=200, height=66, encoding="jpeg"), jpg.tobytes()
            )
    rec = open_recording(path)
    frames = list(rec.frames())
    assert len(frames) == 5
    out = frames[0][1]
    assert out.shape == (66, 200, 3)
    assert out[30, 20, 0] > 200 and out[30, 20, 2] < 60 and out[30, 180].max() < 40
    with open(path, "rb") as f:
        s = make_reader(f).get_summary()
    assert {sc.name for sc in s.schemas.values()} >= {"foxglove.CompressedImage"}


def test_full_queue_drops_are_counted_never_lost_silently(tmp_path: Path) -> None:
    path = tmp_path / "d.mcap"
    n = 3000
    img = _frame(0)
    w = RecordingWriter(path, max_queue=2)
    accepted = 0
    for i in range(n):
        accepted += w.write_frame(FrameMeta(frame_id=i, capture_time_ns=i + 1, width=200, height=66), img)
    stats = w.close()
    assert stats["frame"].written + stats["frame"].dropped == n
    assert stats["frame"].written == accepted
    assert sum(1 for _ in open_recording(path).frames()) == accepted


def test_not_an_mcap_file_is_a_clear_error(tmp_path: Path) -> None:
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"hello world, not mcap")
    with pytest.raises(ValueError, match="not an MCAP"):
        open_recording(bad)
    with pytest.raises(FileNotFoundError):
        open_recording(tmp_path / "missing.mcap")


_CHILD = textwrap.dedent(
    """
    import sys, time, numpy as np
    from protocol.messages import FrameMeta
    from protocol.recording import RecordingWriter
    w = RecordingWriter(sys.argv[1], flush_interval_s=0.1)
    img = np.zeros((66, 200, 3), np.uint8)
    i = 0
    while True:
        img[...] = i % 256
        w.write_frame(FrameMeta(frame_id=i, capture_time_ns=i + 1, width=200, height=66), img)
        w.write_datagram(i + 1, i.to_bytes(8, "little") * 10)
        i += 1
        if i % 20 == 0:
            print(w.stats["frame"].written, flush=True)
        time.sleep(0.002)
    """
)


def test_recording_killed_with_sigkill_is_readable(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-c", _CHILD, str(path)], stdout=subprocess.PIPE, text=True)
    reported: list[tuple[float, int]] = []
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            reported.append((time.monotonic(), int(line)))
            if reported[-1][1] >= 300:
                break
        os.kill(proc.pid, signal.SIGKILL)
        killed_at = time.monotonic()
    finally:
        proc.kill()
        proc.wait(timeout=10)
    assert reported and reported[-1][1] >= 300, f"child wrote too little: {reported[-3:]}"
    rec = open_recording(path)
    frames = list(rec.frames())
    assert rec.complete is False  # no footer: read up to the torn tail
    ids = [m.frame_id for m, _ in frames]
    assert ids == list(range(len(ids))), "frames must be contiguous from the start"
    for meta, img in frames:
        assert int(img[0, 0, 0]) == meta.frame_id % 256
    # everything the writer had written ≥ 0.5 s before the kill is in a closed chunk (flush every 0.1 s)
    old = [n for t, n in reported if t <= killed_at - 0.5]
    if old:
        assert len(ids) >= old[-1]
    dgrams = list(rec.datagrams())
    assert len(dgrams) >= len(ids) - 1
    assert all(int.from_bytes(p[:8], "little") == t - 1 for t, p in dgrams)


@given(st.integers(min_value=0, max_value=2**64 - 1), st.binary(max_size=2048))
def test_datagram_wire_roundtrip(t: int, payload: bytes) -> None:
    assert parse_datagram_wire(datagram_wire(t, payload)) == (t, payload)


def test_datagram_wire_too_short() -> None:
    with pytest.raises(ValueError, match="8-byte"):
        parse_datagram_wire(b"123")
