"""From the game to a model, on real telemetry: ``deepracing record → label → train → evaluate-openloop``.

A real F1 25 capture (the first seconds of ``f1-25-catalunya.pcap``) is sent over UDP to the agent as
the game sends it, with a video file as the frame source; ``deepracing record`` records the session,
``deepracing label`` labels it, and the labels are checked against the capture decoded independently
(the f1-packets 2025 decoder): the label of the frame at session time t must be the player car's world
positions at t + τ (τ = 0 … horizon) expressed in the car's ego frame at t. The frame times themselves
are checked against the sender's own clock. Then one short training run and an open-loop evaluation.
"""

from __future__ import annotations

import importlib.util
import json
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.net_helpers import free_port

REPO = Path(__file__).resolve().parents[2]
CAPTURE = REPO / ".." / "shared" / "data" / "captures" / "f1-25-catalunya.pcap"
ORACLE = Path(sys.prefix) / "oracles" / "f1-packets-2025.1.1" / "f1" / "packets.py"
SECONDS = 6.0  # of the capture: the player's car at 40–50 m/s through turns 1–3
HORIZON_S, POINTS = 1.4, 60
# Label vs the capture's own positions. Through the same kind of interpolant (a cubic spline of the
# packets' positions over their session time) they differ along the path by the decoders and float32
# storage only (measured ≤ 0.026 m), and across it by the heading at t: the labeller's rotation spline vs
# the direction vectors interpolated linearly here, ≤ 1.4 mrad measured, ≤ 0.11 m at 80–100 m ahead.
# Between packets the capture itself is uncertain: its motion packets carry session times up to ≈ 15 ms
# off the 60 Hz physics frames their poses belong to (distance travelled / |velocity| comes in steps of
# 1/60 s while the session-time steps do not), so at 80 m/s a linear and a cubic interpolant differ by
# up to ≈ 0.5 m (measured 0.51 m).
ALONG_TOL_M, ACROSS_TOL_M = 0.05, 0.20  # cubic reference: ego x, ego y
LINEAR_TOL_M = 0.75  # linear reference: distance
# a frame's session time vs the sender's clock at its capture instant, p95 (loopback, kernel receive
# stamps; measured 0.08 ms for every frame: the sender keeps its schedule, the fit finds it)
FRAME_TIME_TOL_S = 0.010

pytestmark = pytest.mark.skipif(not CAPTURE.is_file(), reason=f"no capture at {CAPTURE}")


def _run_in_one_process(*commands: list[str], timeout: float = 240) -> subprocess.CompletedProcess:
    """Several ``deepracing`` commands, one after another, through the real CLI in one fresh process:
    the interpreter, scipy and torch start once (torch alone ≈ 7 s on a loaded 2-core box)."""
    code = (
        "import sys; from launcher.main import main\n"
        f"for argv in {[list(c) for c in commands]!r}:\n"
        "    rc = main(argv)\n"
        "    if rc:\n"
        "        sys.exit(rc)\n"
    )
    return subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=timeout)


def _udp_bound(port: int) -> bool:
    """True once someone listens on 127.0.0.1:port (our bind then fails)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return True
    return False


def _video(path: Path, seconds: float, fps: int = 30) -> None:
    """A 320x180 MJPG 'game screen': a road-like card that changes every frame."""
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (320, 180))
    assert out.isOpened()
    y, x = np.mgrid[0:180, 0:320]
    for i in range(int(seconds * fps)):
        img = np.empty((180, 320, 3), np.uint8)
        img[..., 0] = ((x + 3 * i) % 256).astype(np.uint8)
        img[..., 1] = np.where(y > 80, 70, 200).astype(np.uint8)
        img[..., 2] = ((y * 2 + i) % 256).astype(np.uint8)
        out.write(img)
    out.release()


def _oracle_motion(datagrams: list[bytes]) -> dict[str, np.ndarray]:
    """The player car's pose per motion packet, decoded by f1-packets (not by our protocol.f1)."""
    spec = importlib.util.spec_from_file_location("f1_packets_2025_oracle", ORACLE)
    assert spec is not None and spec.loader is not None
    o = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(o)
    rows = {}
    for d in datagrams:
        h = o.PacketHeader.from_buffer_copy(d)
        if h.packet_format != 2025 or h.packet_id != 0 or h.session_time <= 0:
            continue
        c = o.PacketMotionData.from_buffer_copy(d).car_motion_data[h.player_car_index]
        rows[float(h.session_time)] = (
            c.world_position_x, c.world_position_y, c.world_position_z,
            c.world_forward_dir_x, c.world_forward_dir_y, c.world_forward_dir_z,
            c.world_right_dir_x, c.world_right_dir_y, c.world_right_dir_z,
        )  # fmt: skip
    t = np.array(sorted(rows))
    a = np.array([rows[k] for k in t], dtype=np.float64)
    return {"t": t, "pos": a[:, 0:3], "fwd": a[:, 3:6] / 32767.0, "right": a[:, 6:9] / 32767.0}


def _interp(t: np.ndarray, tq: np.ndarray, v: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(tq, t, v[:, j]) for j in range(v.shape[1])], axis=-1)


def expected_labels(motion: dict[str, np.ndarray], frame_t: np.ndarray, cubic: bool) -> np.ndarray:
    """(N, K, 2) ego x (forward), y (left) of the car's positions at t + τ: positions interpolated
    linearly or by a cubic spline (the labeller's choice) between the packets of the motion run that
    holds t, heading by linear interpolation of the packets' direction vectors."""
    from scipy.interpolate import CubicSpline

    t = motion["t"]
    tau = np.linspace(0.0, HORIZON_S, POINTS)
    f = _interp(t, frame_t, motion["fwd"])
    r = _interp(t, frame_t, motion["right"])
    f /= np.linalg.norm(f, axis=1, keepdims=True)
    left = -r - f * np.sum(-r * f, axis=1, keepdims=True)
    left /= np.linalg.norm(left, axis=1, keepdims=True)
    tq = (frame_t[:, None] + tau[None, :]).ravel()
    if cubic:
        spline = CubicSpline(t, motion["pos"], axis=0)
        p0, future = spline(frame_t), spline(tq)
    else:
        p0, future = _interp(t, frame_t, motion["pos"]), _interp(t, tq, motion["pos"])
    rel = future.reshape(len(frame_t), POINTS, 3) - p0[:, None, :]
    return np.stack([np.einsum("nkd,nd->nk", rel, f), np.einsum("nkd,nd->nk", rel, left)], axis=-1)


def test_record_label_train_evaluate_on_real_f1_25_telemetry(tmp_path: Path) -> None:
    if not ORACLE.is_file():
        pytest.skip(f"f1-packets 2025.1.1 (the independent decoder) is not at {ORACLE}")
    from capture_agent.telemetry.replay import load_capture, send_capture
    from protocol.recording import open_recording

    video, rec, ds, tr, ev = (tmp_path / n for n in ("game.avi", "drive.mcap", "ds", "train", "eval"))
    _video(video, SECONDS + 8)
    items = load_capture(CAPTURE, seconds=SECONDS)
    assert items and items[-1][0] - items[0][0] == pytest.approx(SECONDS, abs=0.1)

    # ---- the agent records, as on the game PC (a 3:1 --roi band of the 320x180 screen) ----
    udp, zport = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_STREAM)
    agent = subprocess.Popen(
        [sys.executable, "-m", "launcher.main", "record", str(rec), "--frame-source", f"video:{video}",
         "--roi", "0,54,320,106", "--udp-host", "127.0.0.1", "--udp-port", str(udp), "--car", "game",
         "--listen", f"tcp/127.0.0.1:{zport}", "--status-interval", "0", "--seconds", "40"],
        cwd=REPO, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    log: list[str] = []
    threading.Thread(target=lambda: log.extend(iter(agent.stderr.readline, "")), daemon=True).start()
    try:
        end = time.monotonic() + 30
        while not _udp_bound(udp) and agent.poll() is None and time.monotonic() < end:
            time.sleep(0.05)
        assert _udp_bound(udp), f"the agent never listened on UDP {udp}: {log[-5:]}"
        sent_ns, late_ns = send_capture(items, "127.0.0.1", udp)  # real time, as the game sends
        time.sleep(0.3)
        agent.send_signal(signal.SIGINT)
        assert agent.wait(30) == 0, log[-10:]
    finally:
        if agent.poll() is None:
            agent.kill()
            agent.wait(10)
    final = json.loads(next(line for line in log if line.startswith("final: "))[len("final: ") :])
    assert final["datagrams"] == len(items) and final["garbage"] == 0
    recording = open_recording(rec)
    assert recording.complete and recording.car_id == "game"
    assert [p for _, p in recording.datagrams()] == [d for _, d in items]  # every datagram, in order

    # ---- label, train one short run, evaluate it open loop (the commands a user runs, in one process) ----
    r = _run_in_one_process(
        ["label", str(rec), "--out", str(ds), "--no-progress"],
        ["train", "bezier_no3d", "--data", str(ds), "--out", str(tr), "--epochs", "1", "--train-limit", "64",
         "--batch-size", "16", "--threads", "2", "--no-progress"],
        ["evaluate-openloop", str(tr / "best.pt"), "--data", str(ds), "--split", "all", "--out", str(ev),
         "--limit", "32", "--no-plots", "--no-progress"],
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    manifest = json.loads((ds / "manifest.json").read_text())
    from training.dataset import LabelledDataset

    data = LabelledDataset.open(ds)
    frame_t = np.asarray(data.arrays["session_time"], np.float64)
    capture_ns = np.asarray(data.arrays["capture_ns"], np.int64)
    labels = np.asarray(data.arrays["positions"], np.float64)
    assert manifest["horizon_s"] == HORIZON_S and labels.shape[1:] == (POINTS, 2)
    # the capture's own motion runs: the game puts the car on track 1.54 s in (a jump of 185 m between
    # two packets, the car standing still before it); a label never spans that jump
    motion = _oracle_motion([d for _, d in items])
    assert np.median(np.diff(motion["t"])) == pytest.approx(0.05, abs=0.005)  # this capture's 20 Hz motion
    step = np.linalg.norm(np.diff(motion["pos"], axis=0), axis=1)
    cuts = np.flatnonzero(step > 50.0) + 1
    assert len(cuts) == 1 and motion["t"][cuts[0]] == pytest.approx(1.59, abs=0.01)
    runs = np.split(np.arange(len(motion["t"])), cuts)
    spans = [(motion["t"][r[0]], motion["t"][r[-1]]) for r in runs]
    # frames of the labelled spans (each run's length less the horizon) at the video's 30 Hz
    assert len(frame_t) >= 0.8 * 30 * sum(max(0.0, b - a - HORIZON_S) for a, b in spans), len(frame_t)
    assert manifest["frame_rate_hz"] == pytest.approx(30.0, rel=0.05)
    assert not any(k.startswith("camera_") for k in manifest)  # a game recording names no camera

    # frame times: the game's session time at each frame's capture instant, from the sender's own clock
    # (the replay's schedule: session time runs with the monotonic clock from the first datagram's due time)
    due0 = sent_ns[0] - late_ns[0]
    truth = items[0][0] + (capture_ns - due0) / 1e9
    err = np.abs(frame_t - truth)
    assert np.quantile(err, 0.95) < FRAME_TIME_TOL_S, np.quantile(err, [0.5, 0.95, 1.0])

    # labels vs the capture's own future positions, in the ego frame at the frame's time
    for run, (a, b) in zip(runs, spans, strict=True):
        sel = (frame_t >= a) & (frame_t <= b)
        assert np.all(frame_t[sel] + HORIZON_S <= b + 1e-6)  # inside one run, horizon included
        if not sel.any():
            continue
        part = {k: v[run] for k, v in motion.items()}
        err = np.abs(labels[sel] - expected_labels(part, frame_t[sel], cubic=True))
        assert err[..., 0].max() < ALONG_TOL_M and err[..., 1].max() < ACROSS_TOL_M, err.reshape(-1, 2).max(0)
        dist = np.linalg.norm(labels[sel] - expected_labels(part, frame_t[sel], cubic=False), axis=-1)
        assert dist.max() < LINEAR_TOL_M, dist.max()
    assert sum(((frame_t >= a) & (frame_t <= b)).sum() for a, b in spans) == len(frame_t)
    # on track the car brakes from 82 to under 40 m/s into turn 1: the last label point lies 30–120 m ahead
    ahead = labels[frame_t > spans[-1][0], -1, 0]
    assert ahead.min() > 30 and ahead.max() < 120 and ahead.max() - ahead.min() > 40
    assert np.abs(labels[:, 0]).max() < 1e-3  # τ = 0 is the car itself

    # ---- the model trained on it, and its open-loop report ----
    from capture_agent.calibrate import read_checkpoint_metadata

    meta = read_checkpoint_metadata(tr / "best.pt")
    assert meta["image_width"] == 200 and meta["image_height"] == 66 and meta["horizon_s"] == HORIZON_S
    assert meta["extra"]["frame_rate_hz"] == pytest.approx(30.0, rel=0.05)
    row = json.loads((ev / "report.json").read_text())["rows"][0]
    assert row["model"] == "bezier_no3d" and np.isfinite(row["ade_m"]) and row["ade_m"] > 0
