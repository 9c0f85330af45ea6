"""THE closed-loop tests: real processes on loopback — simulator (joystick driver, lockstep), agent,
server (the shipped checkpoint) and controller, started by `deepracing demo` — and the controller
drives the simulated car from the server's predictions through the agent's joystick backend.

The real-process loop must be the loop `deepracing evaluate-closedloop` runs in-process (simulator
rendering at model size every 1/60 s → model → controller.pure_pursuit_control.control):

* the fast test records the real loop (agent ``--record``) and replays the recorded commands in an
  in-process simulator: every frame the server got must be bit-identical to ``sim.render`` at the
  model's size, and every command must be what the in-process law computes from that window and the
  simulator's own speed. (It failed on each cause of the old 170–195 m vs ≈ 1 km gap: the demo's
  simulator drew a 1280×720 screen that the agent squashed to 200×66 — mean pixel error 18 —, the
  controller pursued with the car-telemetry packet's integer, one-frame-old km/h, and in ~2 % of the
  frames a frame's prediction overtook that frame's telemetry, so the previous frame's was used.)
* the real-time tests drive as a user's `deepracing demo` does, with the controller's age limits
  and latency compensation on (lockstep turns them off): one full lap in the default run, three in
  the slow suite, each completed with at most one boundary failure a lap;
* the slow lockstep test drives a full lap both ways: the shipped checkpoint laps the built-in
  circuit in-process and through the real processes, with lap times within 10 % and boundary
  failures within 3 of each other (the loops still differ in the last bits: the server's inference
  path, the yaw rate of the traction cap, the braking wait for the first window).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from inference_server.config import CHECKPOINT_DIR


def _shipped() -> Path | None:
    from inference_server.config import default_checkpoint
    from protocol.errors import UsageError

    try:
        return default_checkpoint()
    except UsageError:
        return None


def _need_checkpoint() -> Path:
    ckpt = _shipped()
    if ckpt is None:
        pytest.skip(f"no trained checkpoint shipped in {CHECKPOINT_DIR} yet: the closed loop needs a model that drives")
    return ckpt


def _demo(
    tmp_path: Path, ckpt: Path, sim_seconds: float | None, *extra: str, laps: int = 1, timeout_s: float = 560
) -> dict:
    """``deepracing demo`` as a user runs it; lockstep for ``sim_seconds`` simulated seconds, or
    (``sim_seconds=None``) in real time, the controller's age limits and latency compensation on."""
    report, metrics = tmp_path / "report.json", tmp_path / "metrics.json"
    lockstep = ["--lockstep", "--extra", f"sim:--max-time={sim_seconds:g}"] if sim_seconds is not None else []
    cmd = [
        sys.executable,
        "-m",
        "launcher.main",
        "demo",
        *lockstep,
        "--laps",
        str(laps),
        "--plain",
        "--checkpoint",
        str(ckpt),
        "--metrics-json",
        str(metrics),
        "--report-json",
        str(report),
        "--log-dir",
        str(tmp_path / "logs"),
        "--duration",
        str(int(timeout_s - 60)),
        *extra,
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
    print(proc.stdout[-3000:])
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
    return json.loads(report.read_text())


def _replay(recording: Path, ckpt: Path):
    """Yield (frame_id, recorded frame, in-process render, in-process state, recorded window or None,
    first recorded command of that frame or None), stepping an in-process simulator once per recorded
    command (lockstep: one joystick write = one simulator frame) until it reaches the frame's own
    simulator time (a sim frame carries it exactly). Frames are placed by that time, not by where the
    agent's threads logged them: on a loaded box a command was logged after the frame it produced."""
    from protocol.recording import open_recording
    from simulator.world import SimConfig, Simulator

    events = sorted(open_recording(recording).events(("frame", "command")), key=lambda e: e[1])
    commands = [v for kind, _t, v in events if kind == "command"]
    frames = sorted((v for kind, _t, v in events if kind == "frame"), key=lambda f: f[0].frame_id)
    first_cmd: dict = {}
    for c in commands:
        if not c.safe and c.source_frame_id is not None:
            first_cmd.setdefault(c.source_frame_id, c)
    sim = Simulator(SimConfig(track="builtin", frame_rate=60.0), seed=0)
    st = sim.reset()
    from inference_server.models.base import read_metadata

    md = read_metadata(ckpt)
    window: list[np.ndarray] = []
    applied = 0
    for meta, data in frames:
        assert meta.session_time is not None, meta
        while sim.time < meta.session_time - 0.5 * sim.dt:
            assert applied < len(commands), f"frame {meta.frame_id} at {meta.session_time} s: commands ran out"
            c = commands[applied]
            st = sim.step(c.steer, c.throttle, c.brake)
            applied += 1
        assert abs(sim.time - meta.session_time) < 0.5 * sim.dt, (meta.frame_id, sim.time, meta.session_time)
        rec = np.frombuffer(data, np.uint8).reshape(meta.height, meta.width, 3)
        window.append(rec)
        del window[: -md.context_length]
        full = list(window) if len(window) == md.context_length else None
        yield meta.frame_id, rec, sim.render(md.image_width, md.image_height), st, full, first_cmd


@pytest.mark.timeout(300)
def test_the_real_loop_sees_and_steers_exactly_like_the_in_process_loop(tmp_path):
    ckpt = _need_checkpoint()
    import torch

    from inference_server.models.registry import load_checkpoint

    rec = tmp_path / "loop.mcap"
    # eager: the server's model numerics equal the in-process forward (onnx/bf16 differ by ~1e-3)
    r = _demo(tmp_path, ckpt, 5.0, "--accel", "eager", "--extra", f"agent:--record={rec}", timeout_s=240)
    # driven by predictions: most commands are not fail-safe ones, and each measured frame has a latency
    assert r["commands"] > 250 and r["safe_commands"] < 0.1 * r["commands"], r
    assert r["frames_measured"] > 250
    assert r["capture_to_command_applied_ms"]["p50"] > 0

    model = load_checkpoint(ckpt)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # one small window at a time: a second intra-op thread only waits on a busy box
    try:
        compared, worst_steer, worst_pedal, speed = _compare(rec, ckpt, model)
    finally:
        torch.set_num_threads(threads)
    print(f"{compared} commands compared: worst |steer diff| {worst_steer:.2e}, worst pedal diff {worst_pedal:.2e}")
    assert compared > 250
    assert speed > 25.0  # fast enough that pure pursuit's lookahead (γ·v over its 6 m floor) depends on speed


def _compare(rec: Path, ckpt: Path, model) -> tuple[int, float, float, float]:
    """Replay ``rec`` in-process; every frame must equal the in-process render and every command the
    in-process law's (TrajectoryPilot, as evaluate-closedloop drives) on the simulator's own speed."""
    import torch

    from evaluation.closedloop import ClosedLoopConfig, TrajectoryPilot
    from simulator.world import SimConfig

    md = model.metadata
    pilot = TrajectoryPilot(md, SimConfig().vehicle, ClosedLoopConfig(checkpoint=ckpt))
    compared, worst_steer, worst_pedal, speed = 0, 0.0, 0.0, 0.0
    for fid, recorded, rendered, st, window, first_cmd in _replay(rec, ckpt):
        diff = np.abs(recorded.astype(int) - rendered.astype(int))
        assert diff.max() == 0, (
            f"frame {fid}: the server got other pixels than sim.render({md.image_width}, {md.image_height}) "
            f"in-process (mean |diff| {diff.mean():.2f}, max {diff.max()})"
        )
        speed = st.speed
        cmd = first_cmd.get(fid)
        if window is None or cmd is None:
            continue
        with torch.no_grad():
            out = model(model.normalise(torch.from_numpy(np.stack(window)[None])))[0].numpy()
        mine = pilot.control(out, st.speed, st.yaw_rate, 1 / 60)
        d_steer = abs(cmd.steer - mine[0])
        # the traction cap works on the controller's yaw rate from telemetry headings, the in-process one
        # on the simulator's own: a few thousandths of throttle at most
        d_pedal = abs(cmd.throttle - mine[1]) + abs(cmd.brake - mine[2])
        assert d_steer < 3e-4 and d_pedal < 0.02, f"frame {fid} at {st.speed:.2f} m/s: real {cmd}, in-process {mine}"
        worst_steer, worst_pedal = max(worst_steer, d_steer), max(worst_pedal, d_pedal)
        compared += 1
    return compared, worst_steer, worst_pedal, speed


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_the_real_loop_drives_a_lap_like_the_in_process_evaluation(tmp_path):
    ckpt = _need_checkpoint()
    from evaluation.closedloop import ClosedLoopConfig, evaluate_closedloop

    seconds = 150.0  # a lap is ≈ 90 s simulated
    inproc = evaluate_closedloop(
        ClosedLoopConfig(checkpoint=ckpt, max_seconds=seconds, progress=False, out=tmp_path / "eval")
    )["summary"]
    r = _demo(tmp_path, ckpt, seconds)
    summary = (r["simulator_metrics"] or {}).get("summary", {})
    print(
        f"in-process: {inproc['distance_m']:.0f} m, {inproc['successful_laps']} laps, "
        f"{inproc['boundary_failures']} boundary failures, lap {inproc['mean_lap_time_s']} s; real processes: "
        f"{r['progress_m']:.0f} m, {summary.get('laps_completed')} laps, {summary.get('boundary_failures')} "
        f"boundary failures, lap {summary.get('mean_lap_time_s')} s"
    )
    assert r["commands"] > 3000 and r["safe_commands"] < 0.01 * r["commands"], r
    # measured with the shipped checkpoint: in-process 1 lap, 86.0 s, 1 boundary failure;
    # real processes 1 lap, 85.9 s, 1 boundary failure
    assert inproc["successful_laps"] == 1 and inproc["crashes"] == 0, inproc
    assert summary.get("laps_completed") == 1 and r["crash_progress_m"] is None, r
    assert abs(summary["mean_lap_time_s"] - inproc["mean_lap_time_s"]) < 0.1 * inproc["mean_lap_time_s"]
    assert summary["boundary_failures"] <= inproc["boundary_failures"] + 3


def _realtime_laps(tmp_path: Path, laps: int) -> None:
    ckpt = _need_checkpoint()
    r = _demo(tmp_path, ckpt, None, laps=laps, timeout_s=200 + 130 * laps)
    summary = (r["simulator_metrics"] or {}).get("summary", {})
    print(
        f"real time, {laps} lap(s): {summary.get('laps_completed')} completed, mean lap "
        f"{summary.get('mean_lap_time_s')} s, {summary.get('boundary_failures')} boundary failures, "
        f"{r['safe_commands']} of {r['commands']} commands fail-safe, applied p50 "
        f"{r['capture_to_command_applied_ms']['p50']} ms, simulator at {summary.get('realtime_factor')}x real time"
    )
    assert r["commands"] > 2000 * laps, r  # the four processes ran the loop, whatever the box's speed
    # A real-time lap needs a box that keeps real time: the simulator measures how far it fell behind
    # (realtime_factor, 1.0 = on time). Where it did not keep up, predictions arrive stale and the
    # controller brakes (as it must), so a lost lap says that about the box, not about the loop: then,
    # and only when the lap was lost, the test skips with the figures (the lockstep test above still
    # checks the loop frame for frame). A box that keeps real time must drive the lap.
    rf = float(summary.get("realtime_factor") or 0.0)
    lapped = summary.get("laps_completed") == laps and r["crash_progress_m"] is None
    if not (lapped and summary["boundary_failures"] <= laps) and rf < 0.95:
        pytest.skip(
            f"this box did not keep real time (simulator at {rf:.2f}x real time, capture → command applied p50 "
            f"{r['capture_to_command_applied_ms']['p50']} ms, {r['safe_commands']} of {r['commands']} commands "
            f"fail-safe): {summary.get('laps_completed')} of {laps} laps, {summary.get('boundary_failures')} "
            "boundary failures"
        )
    assert lapped, r
    # the shipped checkpoint: 0-1 boundary failures a lap in real time (lockstep: 1); the expert laps in 58 s
    assert summary["boundary_failures"] <= laps, summary
    assert 55.0 < summary["mean_lap_time_s"] < 110.0, summary
    # driven by predictions, not by the fail-safe: the safe ones are mostly the first window's wait (4 % with
    # four other busy processes on the 2 cores); a box that fell behind real time and still lapped had 19 %
    if rf >= 0.95:
        assert r["safe_commands"] < 0.15 * r["commands"], r


@pytest.mark.timeout(480)
def test_a_real_time_lap_through_the_four_processes(tmp_path):
    _realtime_laps(tmp_path, 1)


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_three_real_time_laps_through_the_four_processes(tmp_path):
    _realtime_laps(tmp_path, 3)
