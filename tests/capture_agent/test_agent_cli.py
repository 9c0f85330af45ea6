"""`deepracing agent | record | replay | latency` user mistakes: bad files, ports, endpoints, sizes → one line."""

from __future__ import annotations

from tests.launcher.cli_helpers import assert_usage_error, run_cli


def test_a_capture_that_is_not_one(tmp_path):
    bad = tmp_path / "ten.pcap"
    bad.write_bytes(b"0123456789")
    r = run_cli("agent", "--replay-capture", str(bad), "--frame-source", "none", "--no-udp", "--seconds", "1")
    assert_usage_error(r, str(bad), "is not a pcap or pcapng capture")
    r = run_cli("latency", "clock", "--send-capture", str(bad), "--udp-port", "0", "--seconds", "1")
    assert_usage_error(r, str(bad), "is not a pcap or pcapng capture")


def test_a_recording_that_is_not_one(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(bytes(range(200)))
    assert_usage_error(run_cli("replay", str(junk)), str(junk), "not an MCAP file")
    assert_usage_error(run_cli("replay", str(tmp_path / "none.mcap")), "none.mcap")


def test_bad_ports_endpoints_and_sizes():
    assert_usage_error(run_cli("agent", "--udp-port", "99999"), "--udp-port", "0–65535")
    assert_usage_error(run_cli("latency", "clock", "--udp-port", "-1"), "--udp-port", "0–65535")
    assert_usage_error(run_cli("latency", "ramp", "--joystick", "sim:x", "--udp-port", "x"), "--udp-port")
    assert_usage_error(run_cli("agent", "--connect", "foo:bar"), "--connect", "'foo:bar'")
    assert_usage_error(run_cli("record", "--listen", "tcp/127.0.0.1:port"), "--listen", "HOST:PORT")
    assert_usage_error(run_cli("agent", "--frame-size", "12"), "frame_size", "WIDTHxHEIGHT")
    assert_usage_error(run_cli("agent", "--max-frames", "-1"), "--max-frames", "positive integer")
    assert_usage_error(run_cli("replay", "x.mcap", "--speed", "-2"), "--speed", "≥ 0")


def test_a_video_that_is_not_one_and_a_bad_car_id(tmp_path):
    junk = tmp_path / "clip.mp4"
    junk.write_bytes(bytes(range(256)) * 4)
    r = run_cli("agent", "--frame-source", f"video:{junk}", "--no-udp", "--seconds", "1")
    assert_usage_error(r, f"cannot open {junk} as a video")  # and no FFmpeg warning line beside it
    r = run_cli("agent", "--frame-source", "none", "--no-udp", "--seconds", "1", "--car", "a/b")
    assert_usage_error(r, "car id 'a/b'")


def test_a_start_that_fails_leaves_an_earlier_recording_untouched(tmp_path):
    """Each thing a user gets wrong after naming the file (a taken UDP port, a missing video, a pad that
    does not exist) fails the start before the recording is opened: the earlier stint at that path stays."""
    import socket

    earlier = tmp_path / "stint1.mcap"
    content = bytes(range(256)) * 64  # stands for an earlier recording: any bytes, compared exactly
    earlier.write_bytes(content)
    taken = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    taken.bind(("127.0.0.1", 0))
    try:
        port = str(taken.getsockname()[1])
        for flags, needle in (
            (["--frame-source", "none", "--udp-host", "127.0.0.1", "--udp-port", port], port),
            (["--frame-source", f"video:{tmp_path / 'missing.mp4'}", "--no-udp"], "missing.mp4"),
            (["--frame-source", "none", "--no-udp", "--joystick", "vjoy:1"], "vJoy"),
        ):
            r = run_cli("record", str(earlier), *flags, "--seconds", "1")
            assert_usage_error(r, needle)
            assert earlier.read_bytes() == content, flags
    finally:
        taken.close()
