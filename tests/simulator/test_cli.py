"""``deepracing sim`` as a real subprocess: metrics JSON, snapshots, UDP, errors, joystick/screen
lockstep through shared memory, real time, clean exit on SIGTERM."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import cv2
import pytest

from protocol.shm import ScreenBuffer, VirtualJoystick

REPO = Path(__file__).resolve().parents[2]


def _sim(*args: str, **kw) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "launcher.main", "sim", "--no-progress", *args],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kw,
    )


def test_expert_lap_metrics_snapshot_and_udp(tmp_path):
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    out = tmp_path / "m.json"
    snap = tmp_path / "snap"
    p = _sim(
        "--track",
        "builtin",
        "--laps",
        "1",
        "--metrics-json",
        str(out),
        "--snapshot",
        str(snap),
        "--udp",
        f"127.0.0.1:{port}",
    )
    try:
        stdout, stderr = p.communicate(timeout=120)
    finally:
        p.kill()
    assert p.returncode == 0, stderr
    rep = json.loads(out.read_text())
    assert rep["track"] == "deepracing-ring"
    assert len(rep["laps"]) == 1
    lap = rep["laps"][0]
    assert set(lap) >= {
        "completed",
        "lap_time_s",
        "boundary_failures",
        "bfs_m",
        "tbf_s",
        "dbf_m",
        "mean_raceline_distance_m",
        "max_raceline_distance_m",
    }
    assert lap["completed"] and lap["boundary_failures"] == 0 and lap["bfs_m"] is None
    assert 50 < lap["lap_time_s"] < 80 and lap["mean_raceline_distance_m"] <= 0.34
    assert rep["summary"]["laps_completed"] == 1
    assert json.loads(stdout.strip().splitlines()[-1])["laps_completed"] == 1
    view = cv2.imread(str(snap / "view_1280x720.png"))
    assert view.shape == (720, 1280, 3)
    assert cv2.imread(str(snap / "view_200x66.png")).shape == (66, 200, 3)
    assert cv2.imread(str(snap / "map.png")) is not None
    # the game's telemetry arrived (the socket buffer keeps the first few hundred datagrams)
    sock.setblocking(False)
    n = 0
    try:
        while True:
            sock.recvfrom(2048)
            n += 1
    except BlockingIOError:
        pass
    sock.close()
    assert n > 50


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--track", "/no/such/place"], "unknown track"),
        (["--track", "missing_track.csv"], "not found"),
        (["--driver", "joystick"], "--joystick"),
        (["--udp", "nohost"], "HOST:PORT"),
        (["--screen-size", "big"], "WIDTHxHEIGHT"),
        (["--packet-format", "1999", "--udp", "127.0.0.1:9"], "1999"),
    ],
)
def test_user_mistakes_are_one_line_errors(args, needle):
    p = _sim(*args)
    _, stderr = p.communicate(timeout=60)
    assert p.returncode == 2
    assert needle in stderr and "Traceback" not in stderr
    assert len(stderr.strip().splitlines()) == 1


def _wait_for(open_fn, proc, timeout=30.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        try:
            return open_fn()
        except FileNotFoundError:
            if proc.poll() is not None:
                raise AssertionError(proc.stderr.read()) from None
            time.sleep(0.05)
    raise AssertionError("the simulator did not create its shared memory")


def test_joystick_lockstep_through_shared_memory(tmp_path):
    inst = uuid.uuid4().hex[:12]
    out = tmp_path / "m.json"
    p = _sim(
        "--driver",
        "joystick",
        "--joystick",
        inst,
        "--screen",
        inst,
        "--screen-size",
        "200x66",
        "--lockstep",
        "--steps-per-command",
        "3",
        "--laps",
        "1",
        "--metrics-json",
        str(out),
    )
    try:
        joy = _wait_for(lambda: VirtualJoystick(inst), p)
        screen = _wait_for(lambda: ScreenBuffer(inst), p)
        assert (screen.width, screen.height) == (200, 66)
        t0 = time.monotonic()
        while screen.read() is None and time.monotonic() - t0 < 10:
            time.sleep(0.01)
        first = screen.read()
        assert first is not None and first.sim_time == 0.0
        frames = [first]
        for k in range(1, 61):
            joy.write(0.0, 1.0, 0.0, sequence=k)
            t0 = time.monotonic()
            while screen.frame_counter == frames[-1].frame_counter and time.monotonic() - t0 < 5:
                time.sleep(0.0005)
            frames.append(screen.read())
            # exactly one screen frame per command, 3 physics frames (1/20 s) later
            assert frames[-1].frame_counter == frames[-2].frame_counter + 1
            assert frames[-1].sim_time == pytest.approx(k * 3 / 60, abs=1e-9)
        # with no new command the world waits
        time.sleep(0.3)
        assert screen.frame_counter == frames[-1].frame_counter
        # the car moved: the view changed
        assert (frames[-1].image.astype(int) - frames[1].image.astype(int)).any()
        joy.close()
        screen.close()
        p.send_signal(signal.SIGTERM)
        p.communicate(timeout=30)
    finally:
        p.kill()
    assert p.returncode == 130
    rep = json.loads(out.read_text())
    assert rep["mode"] == "lockstep" and rep["summary"]["stopped_by_signal"]
    assert rep["summary"]["sim_time_s"] == pytest.approx(3.0, abs=1e-6)
    # the simulator unlinked its blocks on the way out
    with pytest.raises(FileNotFoundError):
        VirtualJoystick(inst)
    with pytest.raises(FileNotFoundError):
        ScreenBuffer(inst)


def test_realtime_mode_holds_the_clock(tmp_path):
    inst = uuid.uuid4().hex[:12]
    out = tmp_path / "m.json"
    t0 = time.monotonic()
    p = _sim("--realtime", "--max-time", "3", "--screen", inst, "--screen-size", "320x180", "--metrics-json", str(out))
    _, stderr = p.communicate(timeout=60)
    assert p.returncode == 0, stderr
    s = json.loads(out.read_text())["summary"]
    assert s["sim_time_s"] == pytest.approx(3.0, abs=0.02)
    # on the wall clock, never ahead of it: a late loop skips ahead rather than running fast, so 3 s of
    # simulated time take at least 3 s (one frame of slack for where the clock starts) whatever the load
    assert s["wall_time_s"] >= 3.0 - 1 / 60
    assert s["realtime_factor"] <= 1.0 + 0.02
    # every frame simulated (a late one is counted, not dropped); how many are late on a loaded box and
    # how close the real-time factor stays to 1 are benchmarks/bench_sim.py's figures
    assert abs(s["frames"] - 180) <= 1 and 0 <= s["late_frames"] <= s["frames"]
    assert time.monotonic() - t0 > 3.0
    if os.name == "posix":
        assert not Path(f"/dev/shm/deepracing-screen-{inst}").exists()
