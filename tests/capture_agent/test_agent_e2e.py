"""The agent as a real subprocess: simulator screen + real game telemetry in, Zenoh out to a real
subscriber, commands back to the simulator's joystick, a recording that accounts for everything,
SIGINT → clean shutdown with the recording closed; then `deepracing replay` republishes it."""

from __future__ import annotations

import itertools
import json
import signal
import socket
import subprocess
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
from ca_helpers import (
    CATALUNYA,
    PYTHON,
    ScreenWriter,
    read_stamp,
    sender_result,
    start_sender,
    zenoh_session,
)

from protocol import keys
from protocol.frame_codec import decode_frame
from protocol.messages import Command, Telemetry
from protocol.recording import open_recording, parse_datagram_wire
from protocol.shm import VirtualJoystick
from tests.net_helpers import free_port, wait_for

needs_capture = pytest.mark.skipif(not CATALUNYA.is_file(), reason=f"real capture {CATALUNYA} not available")


@needs_capture
def test_agent_subprocess_publishes_records_and_drives_the_joystick(tmp_path: Path) -> None:
    inst = uuid.uuid4().hex[:10]
    car = "e2e" + inst[:4]
    udp, zport = free_port(socket.SOCK_DGRAM), free_port()
    rec_path = tmp_path / "session.mcap"
    screen = ScreenWriter(inst, 1280, 720, rate_hz=60).start()
    joy = VirtualJoystick(inst, create=True)
    cmd = [
        PYTHON, "-m", "launcher.main", "agent",
        "--car", car, "--frame-source", f"sim:{inst}", "--udp-host", "127.0.0.1", "--udp-port", str(udp),
        "--record", str(rec_path), "--joystick", f"sim:{inst}", "--deadman-ms", "150", "--safe-brake", "0.6",
        "--listen", f"tcp/127.0.0.1:{zport}", "--status-interval", "1",
    ]  # fmt: skip
    agent = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
    log: list[str] = []
    threading.Thread(target=lambda: log.extend(iter(agent.stderr.readline, "")), daemon=True).start()
    session = None
    try:
        session = zenoh_session(connect=[f"tcp/127.0.0.1:{zport}"])
        got = {"frames": [], "telemetry": [], "raw": [], "frame_age_ns": []}

        def on_frame(s) -> None:
            f = decode_frame(s.payload.to_bytes())
            got["frame_age_ns"].append(time.monotonic_ns() - f.meta.capture_time_ns)  # capture → here
            got["frames"].append(f)

        subs = [
            session.declare_subscriber(keys.frame(car), on_frame),
            session.declare_subscriber(keys.telemetry(car), lambda s: got["telemetry"].append(Telemetry.from_bytes(s.payload.to_bytes()))),
            session.declare_subscriber(keys.telemetry_raw(car), lambda s: got["raw"].append(parse_datagram_wire(s.payload.to_bytes()))),
        ]  # fmt: skip
        assert wait_for(lambda: len(got["frames"]) >= 10, 30), f"no frames: {log[-5:]}"
        alive = session.liveliness().get(keys.alive("agent", car))
        tokens = [r.ok.key_expr for r in alive if r.ok is not None]
        assert [str(k) for k in tokens] == [keys.alive("agent", car)]

        sender = start_sender(udp, 4.0)
        pub = session.declare_publisher(keys.command(car))
        for k in range(30):  # 0.6 s of commands at 50 Hz, while telemetry flows
            pub.put(Command(car_id=car, sequence=k, steer=0.5, throttle=0.7, brake=0.0).to_bytes())
            time.sleep(0.02)
        assert wait_for(lambda: joy.read().throttle == 0.7, 5)
        assert joy.read().steer == 0.5
        assert wait_for(lambda: joy.read().brake == 0.6, 2), "deadman did not fire after commands stopped"
        assert joy.read().throttle == 0.0 and joy.read().steer == 0.0
        sent = sender_result(sender, 60)["sent"]
        assert wait_for(lambda: len(got["telemetry"]) >= 20, 10)
        time.sleep(0.5)
        agent.send_signal(signal.SIGINT)
        assert agent.wait(30) == 0, log[-10:]
        for s in subs:
            s.undeclare()
    finally:
        if agent.poll() is None:
            agent.kill()
            agent.wait(10)
        if session is not None:
            session.close()
        screen.close()
        joy.close()

    final = json.loads(next(line for line in log if line.startswith("final: "))[len("final: ") :])
    assert final["datagrams"] == sent and final["garbage"] == 0 and final["kernel_drops"] in (0, None)
    rec = open_recording(rec_path)
    assert rec.complete, "SIGINT must close the recording with its footer"
    counts = rec.counts()
    # every datagram the socket got is in the recording; every frame captured is recorded and published
    assert counts["telemetry/raw"] == final["datagrams"] == final["recording"]["telemetry/raw"]["written"]
    assert final["recording"]["telemetry/raw"]["dropped"] == 0
    assert counts["frame"] == final["frames"] == final["recording"]["frame"]["written"]
    first = min(f.meta.frame_id for f in got["frames"])  # the subscriber joined after the first frames
    ids = [f.meta.frame_id for f in got["frames"]]
    assert ids == sorted(ids) and len(ids) >= 0.98 * (final["frames"] - first), (len(ids), first, final["frames"])
    assert counts["command"] == 30
    frames = list(rec.frames())
    stamps = [read_stamp(img) for _, img in frames]
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
    # the benchmark holds the ≤ 0.1 % target; here, on a loaded 2-core box beside other tests, a bound
    assert final["frames_skipped"] <= max(3, 0.1 * final["frames"]), final
    with_time = [m.session_time for m, _ in frames if m.session_time is not None]
    assert with_time and all(b >= a - 1e-3 for a, b in itertools.pairwise(with_time))
    # a simulator frame carries the simulation time stamped on it (frame n is written at (n - 1) / 60 s),
    # not the clock sync's wall-clock estimate: a lockstep world's clock does not follow the wall clock
    assert len(with_time) == len(frames)
    assert [m.session_time for m, _ in frames] == pytest.approx([(s - 1) / 60 for s in stamps], abs=1e-9)
    tel = list(rec.telemetry())
    assert len(tel) == len(got["telemetry"]) or len(got["telemetry"]) >= len(tel) - 2
    assert all(t.car_id == car for t in tel)
    raw_pub = [p for _, p in got["raw"]]
    raw_rec = [p for _, p in rec.datagrams()]
    assert raw_pub == raw_rec[: len(raw_pub)] or set(raw_pub) <= set(raw_rec)

    # ---- replay the recording on Zenoh, as fast as possible, to a fresh subscriber ----
    zport2 = free_port()
    listener = zenoh_session(listen=[f"tcp/127.0.0.1:{zport2}"])
    rgot = {"frames": 0, "telemetry": 0, "raw": 0}

    def _inc(key: str):
        return lambda _s: rgot.__setitem__(key, rgot[key] + 1)

    try:
        rsubs = [
            listener.declare_subscriber(keys.frame("replayed"), _inc("frames")),
            listener.declare_subscriber(keys.telemetry("replayed"), _inc("telemetry")),
            listener.declare_subscriber(keys.telemetry_raw("replayed"), _inc("raw")),
        ]
        out = subprocess.run(
            [PYTHON, "-m", "launcher.main", "replay", str(rec_path), "--speed", "8", "--lossless", "--car", "replayed", "--quiet",
             "--connect", f"tcp/127.0.0.1:{zport2}"],
            capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert out.returncode == 0, out.stderr
        summary = json.loads(out.stdout.strip().splitlines()[-1])
        assert summary["replayed"]["frame"] == counts["frame"]
        assert summary["replayed"]["datagram"] == counts["telemetry/raw"]
        # --lossless: nothing is shed when this subscriber falls behind (without it, at 8x beside a CI run and
        # a training run, 27 % were); only what went out before the replay's session had found the
        # subscriber may be missing
        assert wait_for(lambda: rgot["frames"] >= counts["frame"] * 0.8, 20), rgot
        assert rgot["telemetry"] >= counts["telemetry"] * 0.8
        print(f"replayed --lossless: {rgot} of {dict(counts)}")
        for s in rsubs:
            s.undeclare()
    finally:
        listener.close()
    # the agent's capture → publish figures: ordered percentiles, and no more than what this process
    # measured itself for capture → arrival here (publishing comes before arriving, on one clock)
    c2p = final["capture_to_publish_ms"]
    assert 0 < c2p["p50"] <= c2p["p90"] <= c2p["p99"] <= c2p["p99.9"] <= c2p["max"], c2p
    here_ms = np.asarray(got["frame_age_ns"]) / 1e6
    assert c2p["p50"] <= float(np.median(here_ms)) + 0.5, (c2p, np.percentile(here_ms, [50, 90, 99]))


def test_agent_bad_flags_are_one_line_errors(tmp_path: Path) -> None:
    for args, msg in [
        (["--frame-size", "huge"], "frame_size"),
        (["--frame-source", "bogus:1", "--no-udp"], "is not one of"),
        (["--config", str(tmp_path / "missing.toml")], "does not exist"),
    ]:
        out = subprocess.run(
            [PYTHON, "-m", "launcher.main", "agent", *args], capture_output=True, text=True, timeout=60
        )
        assert out.returncode == 2, (args, out.stderr)
        assert msg in out.stderr and "Traceback" not in out.stderr, out.stderr


@needs_capture
def test_record_command_with_a_replayed_capture(tmp_path: Path) -> None:
    """`deepracing record FILE --replay-capture PCAP`: every timed datagram of the capture lands in the file."""
    from capture_agent.telemetry.replay import load_capture

    out = tmp_path / "rec.mcap"
    zport = free_port()
    proc = subprocess.run(
        [PYTHON, "-m", "launcher.main", "record", str(out), "--frame-source", "none", "--no-udp",
         "--replay-capture", str(CATALUNYA), "--replay-speed", "0", "--seconds", "3", "--car", "pcap",
         "--listen", f"tcp/127.0.0.1:{zport}", "--status-interval", "0"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    rec = open_recording(out)
    assert rec.complete and rec.car_id == "pcap"
    expected = [p for _, p in load_capture(CATALUNYA)]
    got = [p for _, p in rec.datagrams()]
    assert got == expected
    tel = list(rec.telemetry())
    assert len(tel) > 300 and all(t.session_uid == 2983502498301918958 for t in tel)
    assert all(abs(t.speed) < 150 for t in tel)
