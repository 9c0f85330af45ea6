"""UDP telemetry: real sockets, garbage counted and ignored, every datagram stamped and recorded,
and the clock sync on the real F1 25 capture replayed in real time from another process."""

from __future__ import annotations

import os
import socket
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from ca_helpers import CATALUNYA, sender_result, start_sender
from hypothesis import given
from hypothesis import strategies as st

from capture_agent.telemetry.pipeline import TelemetryPipeline
from capture_agent.telemetry.replay import CaptureFeeder, load_capture
from capture_agent.telemetry.udp import UdpListener, arrival_stamp
from protocol import f1
from protocol.clock import ClockSync
from protocol.recording import RecordingWriter, open_recording
from tests.net_helpers import wait_for

needs_capture = pytest.mark.skipif(not CATALUNYA.is_file(), reason=f"real capture {CATALUNYA} not available")


def _motion(session_time: float, frame: int, x: float) -> bytes:
    rec = f1.new_packet(2019, f1.PacketId.MOTION)
    rec["header"]["session_time"] = session_time
    rec["header"]["frame_identifier"] = frame
    rec["header"]["session_uid"] = 77
    rec["car_motion_data"][0]["world_position_x"] = x
    rec["car_motion_data"][0]["world_forward_dir_z"] = 32767
    rec["car_motion_data"][0]["world_right_dir_x"] = 32767
    return f1.encode(rec)


def test_garbage_datagrams_are_counted_and_ignored(tmp_path: Path) -> None:
    path = tmp_path / "t.mcap"
    rec = RecordingWriter(path, car_id="5")
    pipe = TelemetryPipeline("5", recorder=rec).start()
    listener = UdpListener(pipe.submit, "127.0.0.1", 0).start()
    garbage = [b"", b"x", os.urandom(7), os.urandom(1343), b"\xe3\x07" + os.urandom(40), _motion(1.0, 1, 0.0)[:-10]]
    good = [_motion(1.0 + k / 60, k + 1, float(k)) for k in range(30)]
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        t_before = time.monotonic_ns()
        for k, g in enumerate(good):
            sock.sendto(g, ("127.0.0.1", listener.port))
            sock.sendto(garbage[k % len(garbage)], ("127.0.0.1", listener.port))
        assert wait_for(lambda: pipe.decoded + pipe.garbage >= 60)
        assert pipe.drain()
    finally:
        sock.close()
        listener.stop()
        pipe.stop()
    stats = rec.close()
    assert listener.received == 60
    assert pipe.decoded == 30 and pipe.garbage == 30
    assert sum(pipe.rejections.values()) == 30 and len(pipe.rejections) >= 2
    assert pipe.telemetry_count == 30 and pipe.latest.position.x == 29.0
    assert listener.kernel_drops() in (0, None)
    assert stats["telemetry/raw"].written == 30 and stats["telemetry"].written == 30
    r = open_recording(path)
    dgrams = list(r.datagrams())
    assert [p for _, p in dgrams] == good  # only the valid ones, in order, byte for byte
    times = [t for t, _ in dgrams]
    assert times == sorted(times) and t_before <= times[0] <= time.monotonic_ns()
    tel = list(r.telemetry())
    assert [t.position.x for t in tel] == [float(k) for k in range(30)]
    assert all(t.car_id == "5" and t.session_uid == 77 for t in tel)


def test_receive_stamps_are_monotonic_clock_at_arrival() -> None:
    got: list[tuple[int, bytes]] = []
    listener = UdpListener(lambda t, p: got.append((t, p)), "127.0.0.1", 0).start()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sent = []
    try:
        for k in range(20):
            before = time.monotonic_ns()
            sock.sendto(k.to_bytes(4, "little"), ("127.0.0.1", listener.port))
            sent.append((before, time.monotonic_ns()))
            time.sleep(0.002)
        assert wait_for(lambda: len(got) == 20)
    finally:
        sock.close()
        listener.stop()
    assert [int.from_bytes(p, "little") for _, p in got] == list(range(20))
    linux = sys.platform.startswith("linux")
    if linux:  # the kernel's arrival stamps, every one of them
        assert listener.kernel_timestamps and listener.stamp_fallbacks == 0
    for (before, after), (t, _p) in zip(sent, got, strict=True):
        assert before <= t  # never before the send
        if linux:
            # the kernel stamps a loopback datagram inside sendto, so the stamp lies between the two
            # clock reads around it however late the listener thread wakes (1 ms: the offset between
            # the wall and monotonic clocks, read at receipt)
            assert t <= after + 1_000_000, (t - before, after - before)
    stamps = [t for t, _ in got]
    assert stamps == sorted(stamps)


_NS = st.integers(0, 10**12)


@given(
    arrivals=st.lists(st.integers(0, 50_000_000), min_size=1, max_size=40).map(sorted),
    offset=st.integers(10**15, 2 * 10**15),
    step_at=st.integers(0, 40),
    step=st.integers(-3_000_000, 3_000_000),
    lag=st.integers(0, 2_000_000),
)
def test_a_wall_clock_step_mid_burst_keeps_stamps_ordered_and_within_the_step(
    arrivals: list[int], offset: int, step_at: int, step: int, lag: int
) -> None:
    """A burst waits in the queue; the wall clock is stepped before datagram ``step_at`` is read
    (what broke the order on a CI host: a 0.3 ms step). Stamps stay in arrival order, never after
    receipt, and each is off by no more than the step."""
    read_at = arrivals[-1] + lag
    previous, stamps = 0, []
    for k, arrived in enumerate(arrivals):
        t_mono = read_at + k * 1_000  # read back to back
        t_real = t_mono + offset + (step if k >= step_at else 0)
        t = arrival_stamp(arrived + offset, t_mono, t_real, previous)
        t = t_mono if t is None else t  # the listener's plain stamp
        assert previous <= t <= t_mono
        assert abs(t - arrived) <= abs(step)
        stamps.append(previous := t)
    assert stamps == sorted(stamps)


@given(t_mono=_NS, offset=_NS, early=st.integers(1_000_000_000, 10**11))
def test_a_stamp_from_after_receipt_or_long_before_is_refused(t_mono: int, offset: int, early: int) -> None:
    assert arrival_stamp(t_mono + offset + 1, t_mono, t_mono + offset, 0) is None  # after receipt
    assert arrival_stamp(t_mono + offset - early, t_mono, t_mono + offset, 0) is None
    assert arrival_stamp(t_mono + offset, t_mono, t_mono + offset, 0) == t_mono


def test_udp_port_in_use_is_a_usage_error() -> None:
    from protocol.errors import UsageError

    a = UdpListener(lambda t, p: None, "127.0.0.1", 0)
    try:
        with pytest.raises(UsageError, match="cannot listen"):
            UdpListener(lambda t, p: None, "127.0.0.1", a.port)
    finally:
        a.stop()


@needs_capture
def test_capture_feeder_fast_feeds_every_timed_datagram() -> None:
    pipe = TelemetryPipeline()
    pipe.start()
    feeder = CaptureFeeder(CATALUNYA, pipe.submit, speed=0).start()
    assert feeder.done.wait(60)
    assert pipe.drain(30)
    pipe.stop()
    n = len(load_capture(CATALUNYA))
    assert feeder.fed == n and pipe.decoded == n and pipe.garbage == 0
    assert pipe.telemetry_count > 300


def _clock_on_capture(seconds: float) -> tuple:
    sync = ClockSync(window_s=3600, max_points=100_000)
    pipe = TelemetryPipeline(clock=sync).start()
    received: list[tuple[int, bytes]] = []

    def submit(t_ns: int, payload: bytes) -> None:
        received.append((t_ns, payload))
        pipe.submit(t_ns, payload)

    listener = UdpListener(submit, "127.0.0.1", 0).start()
    try:
        proc = start_sender(listener.port, seconds, lateness_list=True)
        result = sender_result(proc, timeout=seconds + 60)
        assert wait_for(lambda: pipe.decoded + pipe.garbage >= result["sent"], 10)
        pipe.drain()
    finally:
        listener.stop()
        pipe.stop()
    return sync, received, listener, result


def _check_clock(sync: ClockSync, received: list, listener, result, seconds: float) -> None:
    """The agent's fit, judged against the reference the sender really produced.

    A sender the OS or hypervisor descheduled sends late (the CI box has shown 99 ms); that is
    the reference's error, which no receiver can fit away. So the 2 ms bound is asserted over every
    datagram the sender sent within 1 ms of its due time, and over all of them when none was late.
    """
    rep = sync.report()
    assert listener.received == result["sent"] == len(load_capture(CATALUNYA, seconds)) == len(received)
    assert rep.span_s > seconds * 0.9
    assert abs(rep.slope - 1.0) < 1e-4, rep
    assert rep.r2 > 0.999999
    assert rep.inlier_residual_ms["p99"] <= 2.0, rep.inlier_residual_ms
    late_ms = np.asarray(result["late_us"]) / 1e3
    on_time = late_ms <= 1.0
    if on_time.mean() <= 0.9:  # a reference this bad judges nothing: the box, not the receiver, was late
        pytest.skip(f"the sender ran late for {100 * (1 - on_time.mean()):.0f} % of datagrams (box too busy to judge)")
    residual_ms = np.array([abs(float(f1.decode(p).session_time) - sync.estimate(t)) * 1e3 for t, p in received])
    assert np.percentile(residual_ms[on_time], 99) <= 2.0, (result["late_ms"], rep.residual_ms)
    if on_time.all():
        assert rep.residual_ms["p99"] <= 2.0, rep.residual_ms


@needs_capture
def test_clock_sync_on_real_capture_5s() -> None:
    _check_clock(*_clock_on_capture(5.0), 5.0)


@needs_capture
@pytest.mark.slow
def test_clock_sync_on_real_capture_20s() -> None:
    _check_clock(*_clock_on_capture(20.0), 20.0)


@needs_capture
def test_all_cars_telemetry_from_real_motion_packets() -> None:
    raws, tels = [], []

    class Out:
        def raw(self, t, p):
            raws.append(p)

        def telemetry(self, tel):
            tels.append(tel)

    pipe = TelemetryPipeline("7", output=Out(), all_cars=True)
    data = load_capture(CATALUNYA, 3)
    for k, (_, p) in enumerate(data):
        pipe.process(1000 + k, p)
    motions = pipe.by_packet[f1.PacketId.MOTION]
    assert motions > 20 and len(raws) == len(data)
    others = [t for t in tels if t.car_id != "7"]
    ids = {t.car_id for t in others}
    assert len(ids) >= 10 and all(i.startswith("7-") for i in ids)
    assert len(others) >= 10 * motions
    player = [t for t in tels if t.car_id == "7"]
    assert len(player) == pipe.telemetry_count == motions
    idx = f1.decode(data[0][1]).player_car_index
    mine = [t for t in others if t.car_id == f"7-{idx:02d}"]
    assert mine and mine[-1].position == player[-1].position
