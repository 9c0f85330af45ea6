"""The controller as a real process on real Zenoh (loopback): commands, fail-safe timing, resume, shutdown.

Topology: this test process is a Zenoh router on a free loopback port; the controller
(``deepracing controller --connect ...``) and a prediction source process (prediction_source.py,
the server's wire behaviour: liveliness token + Prediction JSON) connect to it. The test publishes
telemetry, subscribes the commands, and kills / freezes / restarts the source.
"""

from __future__ import annotations

import itertools
import json
import os
import re
import select
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pytest

zenoh = pytest.importorskip("zenoh")

from protocol import keys  # noqa: E402
from protocol.messages import Command, Prediction, Telemetry, Vec3  # noqa: E402
from tests.net_helpers import free_port, wait_for  # noqa: E402

BIN = Path(sys.executable).parent
SOURCE = Path(__file__).resolve().parent / "prediction_source.py"


class Loop:
    """The router, the telemetry feed and the command log of one test."""

    clock_offset_ns = 0  # the game host's clock minus this one's, in the telemetry's stamps

    def __init__(self):
        self.car = "t" + uuid.uuid4().hex[:10]
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        cfg = {
            "mode": "router",
            "scouting": {"multicast": {"enabled": False}},
            "listen": {"endpoints": [self.endpoint]},
        }
        self.session = zenoh.open(zenoh.Config.from_json5(json.dumps(cfg)))
        self.lock = threading.Lock()
        self.commands: list[tuple[int, Command]] = []
        self.predictions: list[tuple[int, int]] = []  # (arrival here, capture)
        self._subs = [
            self.session.declare_subscriber(keys.command(self.car), self._on_command),
            self.session.declare_subscriber(keys.prediction(self.car), self._on_prediction),
        ]
        self.procs: list[subprocess.Popen] = []
        self.speed = 30.0
        self._stop = threading.Event()
        self._tel = threading.Thread(target=self._telemetry, daemon=True)
        self._tel.start()

    def _on_command(self, sample) -> None:
        now = time.monotonic_ns()
        cmd = Command.from_bytes(sample.payload.to_bytes())
        with self.lock:
            self.commands.append((now, cmd))

    def _on_prediction(self, sample) -> None:
        now = time.monotonic_ns()
        try:
            p = Prediction.from_bytes(sample.payload.to_bytes())
        except ValueError:  # the malformed-input test sends garbage on purpose
            return
        with self.lock:
            self.predictions.append((now, p.capture_time_ns))

    def _telemetry(self) -> None:
        pub = self.session.declare_publisher(keys.telemetry(self.car))
        t0, k = time.monotonic(), 0
        while not self._stop.is_set() and k < 60 * 300:
            t = time.monotonic() - t0
            msg = Telemetry(
                car_id=self.car,
                receive_time_ns=time.monotonic_ns() + self.clock_offset_ns,
                session_time=t,
                speed=self.speed,
                velocity=Vec3(z=self.speed),
            )
            pub.put(msg.to_bytes())
            k += 1
            time.sleep(1 / 60)
        pub.undeclare()

    def since(self, t_ns: int) -> list[tuple[int, Command]]:
        with self.lock:
            return [c for c in self.commands if c[0] >= t_ns]

    def start_controller(self, *extra: str) -> subprocess.Popen:
        cmd = [str(BIN / "deepracing"), "controller", "--car", self.car, "--connect", self.endpoint]
        cmd += ["--status-interval", "1", *extra]
        p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.procs.append(p)
        assert wait_for(lambda: self.commands, 20.0), "controller sent nothing within 20 s"
        return p

    def start_controller_quiet(self, *extra: str) -> subprocess.Popen:
        """Start a controller that may stay silent (lockstep): wait for its liveliness token instead."""
        cmd = [str(BIN / "deepracing"), "controller", "--car", self.car, "--connect", self.endpoint, *extra]
        p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.procs.append(p)
        key = keys.alive("controller", self.car)
        alive = wait_for(lambda: [r for r in self.session.liveliness().get(key, timeout=0.3) if r.ok is not None], 20.0)
        assert alive, "controller not alive within 20 s"
        return p

    def start_source(self, *extra: str, name: str = "fake") -> subprocess.Popen:
        cmd = [sys.executable, str(SOURCE), "--connect", self.endpoint, "--car", self.car, "--name", name, *extra]
        p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.procs.append(p)
        ready, _, _ = select.select([p.stdout], [], [], 20.0)
        assert ready and p.stdout.readline().strip() == "ready", "prediction source did not start"
        return p

    def close(self) -> None:
        self._stop.set()
        self._tel.join(timeout=2)
        for p in self.procs:
            if p.poll() is None:
                with_cont(p)
                p.kill()
            p.wait(timeout=10)
        for s in self._subs:
            s.undeclare()
        self.session.close()


def with_cont(p: subprocess.Popen) -> None:
    """A SIGSTOPped process must be continued before it can handle anything but SIGKILL."""
    if p.poll() is None:
        os.kill(p.pid, signal.SIGCONT)


@pytest.fixture
def loop():
    lp = Loop()
    yield lp
    lp.close()


def first_normal(lp: Loop, t_ns: int, timeout: float = 10.0):
    return wait_for(lambda: next((c for c in lp.since(t_ns) if not c[1].safe), None), timeout)


def first_safe(lp: Loop, t_ns: int, timeout: float = 5.0):
    return wait_for(lambda: next((c for c in lp.since(t_ns) if c[1].safe), None), timeout, every_s=0.001)


@pytest.mark.timeout(120)
def test_safe_until_ready_then_follows_then_fails_safe_on_server_kill_and_resumes(loop):
    loop.start_controller()
    # 1. nothing alive: safe commands only, never a steer
    time.sleep(0.3)
    early = loop.since(0)
    assert early and all(c.safe and c.steer == 0.0 and c.throttle == 0.0 and c.brake > 0 for _, c in early)
    assert {c.reason for _, c in early} == {"no inference server alive"}

    # 2. a server is alive but has not predicted yet: still safe, and says why
    t_alive = time.monotonic_ns()
    src = loop.start_source("--delay", "0.6")
    assert wait_for(lambda: any(c.reason == "waiting for the first prediction" for _, c in loop.since(t_alive)), 5.0)
    t_first_pred = wait_for(lambda: loop.predictions and loop.predictions[0][0], 10.0)
    # judged on the controller's and the source's clocks (one host), not on arrival here: on a loaded
    # box the controller's command can reach this process before the prediction it follows does
    first_capture = loop.predictions[0][1]
    assert wait_for(lambda: any(not c.safe for _, c in loop.since(0)), 10.0)
    assert all(c.safe and c.steer == 0.0 for _, c in loop.since(0) if c.publish_time_ns < first_capture)
    assert all(c.capture_time_ns >= first_capture for _, c in loop.since(0) if not c.safe)

    # 3. predictions of a left curve: the car steers left, ticking at 60 Hz, with the timing stamped
    got = first_normal(loop, t_first_pred)
    assert got, "no normal command after the first prediction"
    time.sleep(1.0)
    t1 = time.monotonic_ns()
    time.sleep(1.0)
    t2 = time.monotonic_ns()
    window = [c for ts, c in loop.since(t1) if ts <= t2]
    normal = [c for c in window if not c.safe]
    # the rate is not starved: at least half the 60 Hz tick rate over the window, a margin a loaded
    # 2-core box keeps (the loop's speed is benchmarks/bench_loop.py's figure)
    span_s = (t2 - t1) / 1e9
    assert len(window) >= 0.5 * 60 * span_s, f"only {len(window)} commands in {span_s:.2f} s"
    assert len(normal) >= 0.9 * len(window)
    assert all(c.steer > 0 for c in normal)
    assert all(c.source_frame_id is not None and c.capture_time_ns is not None for c in normal)
    # the stamps obey the rules, whatever the load: the prediction arrived after its capture
    # (controller ≤ total), and a followed prediction was at most stale_after_ms (100) old when
    # checked, which was after it arrived (total ≤ 100 + controller)
    assert all(0 <= c.timing.controller_ms <= c.timing.total_ms <= 100.0 + c.timing.controller_ms for c in normal)
    assert all(c.timing.total_ms == pytest.approx((c.publish_time_ns - c.capture_time_ns) / 1e6) for c in normal)
    seqs = [c.sequence for c in window]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)

    # 4. kill the server mid-run: safe commands at once. Counted in the controller's own commands, not
    # in wall time: the last prediction turns stale 100 ms (6 ticks at 60 Hz) after its capture, the
    # liveliness token goes sooner; a few more for commands already on the way. The wall-clock bound
    # is one a loaded box keeps (how fast is a benchmark's figure, not a test's).
    t_kill = time.monotonic_ns()
    src.kill()
    got = first_safe(loop, t_kill)
    assert got, "no safe command after the server was killed"
    ts, cmd = got
    dt_ms = (ts - t_kill) / 1e6
    still_normal = [c for t, c in loop.since(t_kill) if t < ts]
    print(f"server killed → first safe command after {dt_ms:.1f} ms, {len(still_normal)} normal ones ({cmd.reason})")
    assert len(still_normal) <= 10, f"{len(still_normal)} normal commands after the kill"
    assert dt_ms < 1000.0, f"safe command after {dt_ms:.1f} ms"
    assert cmd.steer == 0.0 and cmd.throttle == 0.0
    src.wait(timeout=10)
    time.sleep(0.3)
    assert all(c.safe for _, c in loop.since(ts))

    # 5. a server returns: normal commands resume (and only after its first prediction)
    t_back = time.monotonic_ns()
    loop.start_source(name="fake2")
    got = first_normal(loop, t_back, 15.0)
    assert got, "commands did not resume after a server came back"
    # it follows a prediction of the new server: compare the capture time it carries, not arrival
    # times (the command can reach this process a moment before the prediction it follows does)
    assert got[1].capture_time_ns >= t_back and got[1].steer > 0
    assert wait_for(lambda: any(cap == got[1].capture_time_ns for _, cap in loop.predictions), 2.0)


@pytest.mark.timeout(120)
def test_hung_server_goes_stale_within_the_limit_and_recovers(loop):
    loop.start_controller("--stale-ms", "100")
    src = loop.start_source("--pipeline-ms", "20")  # frames reach the controller ≈ 20 ms after capture
    assert first_normal(loop, 0, 15.0)
    time.sleep(0.5)
    # freeze the server: its liveliness token lingers, only the predictions stop
    os.kill(src.pid, signal.SIGSTOP)
    t_stop = time.monotonic_ns()
    time.sleep(0.05)
    with loop.lock:
        last_arrival, last_capture = loop.predictions[-1]
    got = first_safe(loop, t_stop)
    os.kill(src.pid, signal.SIGCONT)
    assert got, "no safe command while predictions stopped"
    ts, cmd = got
    assert cmd.reason.startswith("prediction stale"), cmd.reason
    from_arrival = (ts - last_arrival) / 1e6
    from_capture = (ts - last_capture) / 1e6
    print(
        f"predictions stopped → first safe command {from_arrival:.1f} ms after the last one ({from_capture:.1f} ms age)"
    )
    assert from_capture >= 100.0  # not early: the rule is "older than stale_after_ms"
    # and not late: the loop wakes when the prediction turns stale (≈ 80 ms after it arrived here);
    # counted in the controller's own commands after the last prediction (≤ 6 ticks at 60 Hz, a few
    # more in flight), with a wall-clock bound a loaded box keeps
    after_last = [c for t, c in loop.since(last_arrival) if t < ts]
    assert len(after_last) <= 10, f"{len(after_last)} commands between the last prediction and the safe one"
    assert from_arrival < 1000.0
    # the first normal command after the freeze follows a prediction sent after it
    got = first_normal(loop, ts, 10.0)
    assert got, "commands did not resume after the server continued"


@pytest.mark.timeout(60)
def test_sigterm_sends_a_last_safe_command_and_exits_cleanly(loop):
    p = loop.start_controller("--no-watch-server")
    loop.start_source()
    assert first_normal(loop, 0, 15.0)
    time.sleep(1.2)  # one status line (--status-interval 1)
    live = loop.session.liveliness().get(keys.alive("controller", loop.car))
    assert any(r.ok is not None for r in live)
    t = time.monotonic_ns()
    p.send_signal(signal.SIGTERM)
    out, err = p.communicate(timeout=10)
    assert p.returncode == 0, err
    last = loop.since(t)[-1][1]
    assert last.safe and last.reason == "controller stopping"
    assert "stopped after" in out
    assert "cmd/s" in err  # the status line
    time.sleep(0.2)
    assert not [r for r in loop.session.liveliness().get(keys.alive("controller", loop.car)) if r.ok is not None]


def test_controller_never_imports_torch():
    code = (
        "import sys, controller.node, controller.cli, controller.pure_pursuit_control, controller.config; "
        "assert 'torch' not in sys.modules, 'torch imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


@pytest.mark.timeout(60)
def test_lockstep_sends_exactly_one_command_per_prediction(loop):
    # a lockstep world advances once per command: no ticks, no wall-clock age limits
    p = loop.start_controller_quiet("--lockstep", "--lockstep-idle-ms", "400")
    # no prediction yet: only the idle keep-alive, a safe command every 400 ms, advances the world
    assert wait_for(lambda: len(loop.since(0)) >= 3, 10.0), [c.reason for _, c in loop.since(0)]
    boot = loop.since(0)
    assert all(c.safe and c.steer == 0.0 for _, c in boot)
    gaps = [(b[0] - a[0]) / 1e6 for a, b in itertools.pairwise(boot)]
    assert all(g >= 380 for g in gaps), gaps  # never faster than the idle period (load only slows it)
    # predictions 300 ms "old" at 20 Hz: a slow model in a world that waits for it
    src = loop.start_source("--rate", "20", "--pipeline-ms", "300")
    got = first_normal(loop, 0, 15.0)
    assert got
    time.sleep(1.5)
    os.kill(src.pid, signal.SIGSTOP)
    t_stop = time.monotonic_ns()
    time.sleep(0.1)
    with loop.lock:
        during = [c for ts, c in loop.commands if got[0] <= ts <= t_stop]
        preds = sum(1 for ts, _ in loop.predictions if got[0] - 5e7 <= ts <= t_stop)
    assert all(not c.safe for c in during), "a safe command while predictions flowed"
    frames = [c.source_frame_id for c in during]
    assert len(frames) == len(set(frames)), "a prediction was followed twice"
    assert preds - 2 <= len(during) <= preds + 1
    # predictions stop: silence, then the idle keep-alive (safe), not a tick stream
    time.sleep(0.2)
    assert len(loop.since(t_stop + 50_000_000)) == 0
    idle = first_safe(loop, t_stop, 3.0)
    with_cont(src)
    assert idle and (idle[0] - t_stop) / 1e6 >= 300
    p.send_signal(signal.SIGTERM)
    p.communicate(timeout=10)


@pytest.mark.timeout(60)
def test_malformed_inputs_never_crash_the_controller(loop):
    p = loop.start_controller("--no-watch-server")
    pred_pub = loop.session.declare_publisher(keys.prediction(loop.car))
    tel_pub = loop.session.declare_publisher(keys.telemetry(loop.car))
    bad_payloads = [
        b"garbage",
        b"{}",
        b'{"frame_id": 1, "capture_time_ns": 1, "control_points": [[0, "NaN"], [1, 1]], "order": 1, '
        b'"horizon_s": 1, "model_id": "x"}',
        b'{"frame_id": 1, "capture_time_ns": 1, "control_points": [[0, 0], [1, 1], [2, 2]], "order": 1, '
        b'"horizon_s": 1, "model_id": "x"}',
    ]
    for payload in bad_payloads:  # spaced out: the controller's handlers are latest-only
        pred_pub.put(payload)
        time.sleep(0.1)
    for payload in (b'{"receive_time_ns": 1, "session_time": 1, "speed": NaN}', b"\x00\x01"):
        tel_pub.put(payload)
        time.sleep(0.1)
    # an absurd but valid prediction: huge control points overflow the math
    for k in range(5):
        huge = Prediction(
            car_id=loop.car,
            frame_id=100 + k,
            capture_time_ns=time.monotonic_ns(),
            control_points=[(0.0, 0.0), (1e300, 1e300), (-1e300, 1e300), (1e300, -1e300)],
            order=3,
            horizon_s=1e-300,
            model_id="t",
        )
        pred_pub.put(huge.to_bytes())
        time.sleep(0.02)
    time.sleep(0.3)
    assert p.poll() is None, "the controller died"
    t = time.monotonic_ns()
    deadline = time.monotonic() + 3.0  # 10 commands take 1/6 s at 60 Hz; a loaded machine may be slower
    while len(loop.since(t)) < 10 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert len(loop.since(t)) >= 10  # still commanding (safe)
    assert all(c.safe for _, c in loop.since(t))
    p.send_signal(signal.SIGTERM)
    out, err = p.communicate(timeout=10)
    assert p.returncode == 0, err
    assert "Traceback" not in err
    last = out.strip().splitlines()[-1]
    counts = {m.group(2): int(m.group(1)) for m in re.finditer(r"(\d+) (malformed|unfollowable)", last)}
    # six malformed payloads were sent, spaced out; a handler starved on a loaded box keeps only the
    # latest of those that queued up meanwhile, so some may go uncounted, never more than were sent
    assert 3 <= counts["malformed"] <= 6 and counts["unfollowable"] >= 1, last


@pytest.mark.timeout(60)
def test_lockstep_follows_each_prediction_with_the_telemetry_of_its_frame(loop):
    """A lockstep world's frame can reach the controller (as a prediction) before that frame's
    telemetry: the command must wait for it and use its speed — the motion packet's velocity."""
    import numpy as np

    from controller.config import ControllerSettings
    from controller.pure_pursuit_control import PursuitParams, control
    from controller.speed_law import BangBang
    from tests.controller.prediction_source import curve

    loop._stop.set()  # this test feeds the telemetry itself, frame by frame
    loop._tel.join(timeout=2)
    p = loop.start_controller_quiet(
        "--lockstep", "--no-watch-server", "--lockstep-idle-ms", "8000", "--lockstep-telemetry-wait-ms", "2000"
    )
    tel_pub = loop.session.declare_publisher(keys.telemetry(loop.car))
    pred_pub = loop.session.declare_publisher(keys.prediction(loop.car))
    cps = curve("left", 40.0, 1.4, 7)
    params = PursuitParams.from_settings(ControllerSettings())

    def expected_steer(v: float) -> float:
        return control(np.asarray(cps), 1.4, v, params, BangBang()).steer

    def telemetry(t: float, v: float) -> None:
        # Telemetry.speed deliberately disagrees: it is the car-telemetry packet's stale integer km/h
        msg = Telemetry(
            car_id=loop.car, receive_time_ns=time.monotonic_ns(), session_time=t, speed=10.0, velocity=Vec3(z=v)
        )
        tel_pub.put(msg.to_bytes())

    def predict(frame: int, t: float) -> int:
        pred = Prediction(
            car_id=loop.car,
            frame_id=frame,
            capture_time_ns=time.monotonic_ns(),
            session_time=t,
            control_points=cps,
            order=7,
            horizon_s=1.4,
            model_id="t",
        )
        sent = time.monotonic_ns()
        pred_pub.put(pred.to_bytes())
        return sent

    def command_for(frame: int, timeout: float = 5.0):
        return wait_for(lambda: next((c for c in loop.since(0) if c[1].source_frame_id == frame), None), timeout)

    assert expected_steer(60.0) != pytest.approx(expected_steer(30.0), abs=1e-3)  # the speed shows in the steer
    telemetry(1.0, 30.0)
    time.sleep(0.3)
    predict(1, 1.0)  # its frame's telemetry is there: followed at once
    got = command_for(1)
    assert got and not got[1].safe and got[1].steer == pytest.approx(expected_steer(30.0), abs=1e-9)
    # frame 2's prediction overtakes frame 2's telemetry (and the float32 packet time is a hair early)
    sent = predict(2, 1.0 + 1 / 60)
    time.sleep(0.3)
    assert not [c for c in loop.since(sent) if c[1].source_frame_id == 2], "followed with frame 1's telemetry"
    t_tel = time.monotonic_ns()
    telemetry(np.float32(1.0 + 1 / 60).item(), 60.0)
    got = command_for(2)
    assert got and got[1].steer == pytest.approx(expected_steer(60.0), abs=1e-9)
    # followed as soon as its telemetry comes, not at the 2 s wait limit (a margin a loaded box keeps)
    assert (got[0] - t_tel) / 1e6 < 1000, "the waiting prediction was followed only at the wait limit"
    # frame 3's telemetry never comes: after the wait limit (never before) it is followed with the latest there is
    sent = predict(3, 1.0 + 2 / 60)
    got = command_for(3)
    assert got and got[1].steer == pytest.approx(expected_steer(60.0), abs=1e-9)
    assert (got[0] - sent) / 1e6 >= 1950
    p.send_signal(signal.SIGTERM)
    out, _ = p.communicate(timeout=10)
    assert "2 waited for their frame's telemetry (1 in vain)" in out.strip().splitlines()[-1]


def _pedals_after(loop: Loop, t_ns: int, seconds: float = 1.0) -> list[Command]:
    assert first_normal(loop, t_ns), "no normal command"
    time.sleep(seconds)
    return [c for ts, c in loop.since(t_ns) if not c.safe][-20:]


@pytest.mark.timeout(90)
def test_the_checkpoints_speed_scale_reaches_the_speed_law_unless_the_controller_sets_its_own(loop):
    # a straight curve at 40 m/s and a car at 42: at the curve's own speed the car brakes; the
    # checkpoint's calibration 1.2 (sent with each prediction) asks 48 m/s, so it accelerates
    loop.speed = 42.0
    loop.start_source("--curve", "straight", "--speed", "40", "--speed-scale", "1.2")
    follows = loop.start_controller()
    assert all(c.throttle > 0 and c.brake == 0 for c in _pedals_after(loop, time.monotonic_ns()))
    follows.send_signal(signal.SIGTERM)
    out, _ = follows.communicate(timeout=10)
    assert "× the model's speed scale" in out
    # --speed-scale on the controller wins over the checkpoint's: at 1.0 the car brakes again
    own = loop.start_controller("--speed-scale", "1.0")
    assert all(c.brake > 0 and c.throttle == 0 for c in _pedals_after(loop, time.monotonic_ns()))
    own.send_signal(signal.SIGTERM)
    out, _ = own.communicate(timeout=10)
    assert "× 1, the model's steering" in out


@pytest.mark.timeout(90)
def test_the_checkpoints_steering_law_reaches_the_controller_unless_it_sets_its_own(loop):
    # straight for 20 m, then bending left: pure pursuit's point 24 m ahead is still on the straight, while
    # curvature steering read 1 s along the curve (40 m) is well into the bend
    loop.speed = 40.0
    loop.start_source("--curve", "bend", "--speed", "40", "--steering", "curvature")
    follows = loop.start_controller("--curvature-preview", "1.0")
    assert all(c.steer > 0.05 for c in _pedals_after(loop, time.monotonic_ns()))
    follows.send_signal(signal.SIGTERM)
    out, _ = follows.communicate(timeout=10)
    assert "the model's steering" in out
    own = loop.start_controller("--steering", "pursuit", "--curvature-preview", "1.0")
    assert all(abs(c.steer) < 0.02 for c in _pedals_after(loop, time.monotonic_ns()))
    own.send_signal(signal.SIGTERM)
    out, _ = own.communicate(timeout=10)
    assert "pursuit steering" in out
