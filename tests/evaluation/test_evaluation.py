"""Open- and closed-loop evaluation against values computed here by hand.

Known drivers: models whose output is a constant (the last linear layer's weights zeroed, its bias
set), so every open-loop error follows from the dataset's arrays with numpy (a hand-written
Bernstein basis, np.interp for the waypoint times), and in closed loop a Bézier predictor that
always says "straight ahead at 20 m/s": the car must drive a straight line from the start, settle at
20 m/s, never touch a limit, and the metrics must match the same quantities measured here on the
report's own trace with other methods (Euclidean length on the straight, distance to the racing
line by segment projection).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from torch import nn

from evaluation.closedloop import ClosedLoopConfig, evaluate_closedloop
from evaluation.openloop import evaluate_openloop
from inference_server.models.base import save_checkpoint
from inference_server.models.registry import build_model, default_metadata
from protocol.errors import UsageError
from training.dataset import synthetic_dataset

SCALE = 10.0  # output_scale of the trajectory models
STEER, PEDAL = 0.1, 0.3  # the constant end-to-end output
CP = np.array([[2.0 * j, 0.5 * j - 0.1 * j * j] for j in range(8)])  # a constant, curving Bézier output (m)
WP = np.tile([15.0, -1.0], (20, 1))  # constant waypoints (m): its last layer maps each of them alike


def constant_model(md, value: np.ndarray) -> nn.Module:
    """A model of ``md`` whose output is ``value`` whatever the frames."""
    model = build_model(md).eval()
    last = [m for m in model.modules() if isinstance(m, nn.Linear)][-1]
    scale = float(md.extra.get("output_scale", 1.0))
    bias = value.reshape(-1) if value.size == last.out_features else value.reshape(-1, last.out_features)[0]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.copy_(torch.as_tensor(bias / scale, dtype=torch.float32))
        x = torch.randint(0, 256, (2, md.context_length, md.image_height, md.image_width, 3), dtype=torch.uint8)
        out = model(model.normalise(x))
    np.testing.assert_allclose(out.numpy(), np.broadcast_to(value, out.shape), rtol=1e-5, atol=1e-5)
    return model


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval")
    ds = synthetic_dataset(root / "ds", num_recordings=2, frames_per_recording=20)
    outputs = {"pilotnet": np.array([STEER, PEDAL]), "waypoint_no3d": WP, "bezier_no3d": CP}
    out = []
    for name, value in outputs.items():
        md = default_metadata(name, hidden_size=16, extra={"output_scale": SCALE} if name != "pilotnet" else {})
        path = root / f"{name}.pt"
        save_checkpoint(path, constant_model(md, value))
        out.append(path)
    return root, ds, out


def _val(ds, context: int) -> dict:
    """The validation recording's windows of ``context`` frames, by hand: the last recording, every
    frame with context − 1 frames of the same recording before it."""
    arrays = {k: np.load(ds / f"{k}.npy") for k in ("positions", "velocities", "controls", "recording")}
    rec = arrays["recording"]
    idx = np.flatnonzero(rec == rec.max())
    ends = idx[context - 1 :]
    return {k: v[ends] for k, v in arrays.items()}


def test_openloop_metrics_of_constant_models_match_a_hand_calculation(checkpoints):
    root, ds, ckpts = checkpoints
    report = evaluate_openloop(ckpts, ds, root / "report", progress=False)
    rows = {r["model"]: r for r in report["rows"]}

    # end-to-end: RMSE of a constant against steer and throttle − brake
    v = _val(ds, 1)
    steer, pedal = v["controls"][:, 0], v["controls"][:, 1] - v["controls"][:, 2]
    assert rows["pilotnet"]["samples"] == len(steer)
    assert rows["pilotnet"]["steer_rmse"] == pytest.approx(math.sqrt(np.mean((STEER - steer) ** 2)), rel=1e-5)
    assert rows["pilotnet"]["throttle_rmse"] == pytest.approx(math.sqrt(np.mean((PEDAL - pedal) ** 2)), rel=1e-5)

    # Bézier: the curve at the K label times linspace(0, horizon, K), velocity = dB/ds / horizon
    v = _val(ds, 5)
    pos, vel = v["positions"].astype(np.float64), v["velocities"].astype(np.float64)
    k, n, horizon = pos.shape[1], len(CP) - 1, 1.4
    s = np.linspace(0.0, 1.0, k)
    basis = np.array([[math.comb(n, j) * t**j * (1 - t) ** (n - j) for j in range(n + 1)] for t in s])
    dbasis = np.array([[math.comb(n - 1, j) * t**j * (1 - t) ** (n - 1 - j) for j in range(n)] for t in s])
    curve, curve_v = basis @ CP, n * dbasis @ np.diff(CP, axis=0) / horizon
    d = np.linalg.norm(curve - pos, axis=-1)
    row = rows["bezier_no3d"]
    assert row["samples"] == len(pos)
    assert row["ade_m"] == pytest.approx(d.mean(), rel=1e-4)
    assert row["fde_m"] == pytest.approx(d[:, -1].mean(), rel=1e-4)
    assert row["vel_mps"] == pytest.approx(np.linalg.norm(curve_v - vel, axis=-1).mean(), rel=1e-4)
    assert row["lateral_m"] == pytest.approx(np.abs(curve[:, 1] - pos[..., 1]).mean(), rel=1e-4)
    sharp = np.abs(pos[:, -1, 1]) > 10.0
    assert row["sharp_windows"] == int(sharp.sum())
    if sharp.any():
        y, yp = pos[sharp, -1, 1], curve[-1, 1]
        assert row["sharp_turn_ratio"] == pytest.approx(np.sum(np.sign(y) * yp) / np.sum(np.abs(y)), rel=1e-4)
    else:
        assert row["sharp_turn_ratio"] is None

    # waypoints: the labels linearly interpolated to the P waypoint times, velocity by finite differences
    t_lab, t_wp = np.linspace(0.0, horizon, k), np.linspace(0.0, horizon, len(WP))

    def at_wp(a):  # (B, K, 2) → (B, P, 2)
        return np.array([[[np.interp(t, t_lab, a[b, :, c]) for c in range(2)] for t in t_wp] for b in range(len(a))])

    gt, gt_v = at_wp(pos), at_wp(vel)
    d = np.linalg.norm(WP - gt, axis=-1)
    wp_v = np.gradient(WP, horizon / (len(WP) - 1), axis=0)
    row = rows["waypoint_no3d"]
    assert row["samples"] == len(pos)
    assert row["ade_m"] == pytest.approx(d.mean(), rel=1e-4)
    assert row["fde_m"] == pytest.approx(d[:, -1].mean(), rel=1e-4)
    assert row["vel_mps"] == pytest.approx(np.linalg.norm(wp_v - gt_v, axis=-1).mean(), rel=1e-4)

    saved = json.loads((root / "report" / "report.json").read_text())
    assert saved["split"] == "val" and saved["rows"] == report["rows"]
    md = (root / "report" / "report.md").read_text()
    assert f"| pilotnet | {ckpts[0]} | {rows['pilotnet']['samples']} | {rows['pilotnet']['steer_rmse']:.3f} |" in md
    assert "0.179 / 0.317" in md  # the paper's figures beside ours
    assert report["plots"] == ["paths.png", "errors.png"]
    for p in report["plots"]:
        assert (root / "report" / p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_openloop_errors(checkpoints, tmp_path):
    _root, ds, ckpts = checkpoints
    with pytest.raises(UsageError, match="does not exist"):
        evaluate_openloop([tmp_path / "none.pt"], ds, tmp_path / "r", progress=False)
    with pytest.raises(UsageError, match="does not exist"):
        evaluate_openloop(ckpts[:1], tmp_path / "nods", tmp_path / "r", progress=False)


def _to_polyline(points: np.ndarray, line: np.ndarray) -> np.ndarray:
    """Distance of each point (P, 2) to the closed polyline ``line`` (Q, 2), segment by segment."""
    a = line
    d = np.roll(line, -1, axis=0) - line
    t = np.clip(((points[:, None] - a) * d).sum(-1) / np.maximum((d * d).sum(-1), 1e-12), 0.0, 1.0)
    return np.linalg.norm(points[:, None] - (a + t[..., None] * d), axis=-1).min(axis=1)


def test_closedloop_of_a_straight_ahead_driver_matches_its_trace(tmp_path):
    """'Straight ahead at 20 m/s' from the start line, 8 s: the built-in circuit's start straight is
    longer than the ≈ 140 m it covers, so it never leaves the track and completes no lap."""
    from simulator.track import load_track

    v_target, horizon, n = 20.0, 1.4, 7
    cp = np.stack([np.arange(n + 1) * v_target * horizon / n, np.zeros(n + 1)], axis=1)  # B(s) = (v·h·s, 0)
    md = default_metadata("bezier_no3d", hidden_size=16, horizon_s=horizon, extra={"output_scale": SCALE})
    ckpt = tmp_path / "straight.pt"
    save_checkpoint(ckpt, constant_model(md, cp))
    # an uncalibrated checkpoint (speed scale 1.0 in its metadata): the curve's own speed
    cfg = ClosedLoopConfig(checkpoint=ckpt, max_seconds=8.0, out=tmp_path / "cl", progress=False)
    report = evaluate_closedloop(cfg)
    assert report["config"]["speed_scale"] == 1.0
    s, run = report["summary"], report["runs"][0]
    trace = np.asarray(run["trace"])  # (time, x, z, speed, steer, throttle, brake) every 6th step
    xz, speed = trace[:, 1:3], trace[:, 3]
    track = load_track("builtin")
    start, heading = track.start_pose()

    # the path: a straight line from the start pose along its heading (steer 0 throughout)
    along = np.array([math.cos(heading), math.sin(heading)])
    rel = xz - start
    assert np.abs(trace[:, 4]).max() < 1e-9
    assert np.abs(rel @ np.array([-along[1], along[0]])).max() < 0.05
    # the speed law holds the curve's speed: 20 m/s once it got there
    settled = speed[trace[:, 0] > 5.0]
    assert settled.mean() == pytest.approx(v_target, abs=0.5) and settled == pytest.approx(v_target, abs=1.0)
    # never off the track, no lap, the whole 8 s
    assert s["model"] == "bezier_no3d" and s["crashes"] == 0 and s["successful_laps"] == 0
    assert s["boundary_failures"] == 0 and s["bfs_m"] is None and s["tbf_s"] is None
    assert run["summary"]["sim_time_s"] == pytest.approx(8.0, abs=1 / 60 + 1e-9)
    # distance: progress along the straight centre line = the Euclidean length driven (the trace
    # stops at most 5 steps before the last pose)
    driven = float(rel[-1] @ along)
    rl = _to_polyline(xz, track.raceline.xy)
    print(
        f"straight ahead: {s['distance_m']:.2f} m (trace {driven:.2f} m), racing line {s['mean_raceline_distance_m']:.3f}"
        f" m (trace {rl.mean():.3f} m), speed after 5 s {speed[trace[:, 0] > 5.0].min():.2f}-"
        f"{speed[trace[:, 0] > 5.0].max():.2f} m/s"
    )
    assert s["distance_m"] == pytest.approx(driven, abs=5 / 60 * v_target + 0.5)
    # distance to the racing line, by segment projection on the trace's samples
    assert s["mean_raceline_distance_m"] == pytest.approx(rl.mean(), abs=0.05 + 0.05 * rl.mean())
    assert json.loads((tmp_path / "cl" / "report.json").read_text())["summary"] == s
    assert (tmp_path / "cl" / "closedloop.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_closedloop_follows_the_checkpoints_speed_calibration_unless_given_one(tmp_path):
    v_curve, horizon, n = 16.0, 1.4, 7
    cp = np.stack([np.arange(n + 1) * v_curve * horizon / n, np.zeros(n + 1)], axis=1)
    md = default_metadata("bezier_no3d", hidden_size=16, horizon_s=horizon, extra={"output_scale": SCALE})
    ckpt = tmp_path / "calibrated.pt"
    save_checkpoint(ckpt, constant_model(md.model_copy(update={"speed_scale": 1.25}), cp))

    def settled(**knobs) -> tuple[float, dict]:
        cfg = ClosedLoopConfig(checkpoint=ckpt, max_seconds=7.0, out=tmp_path / "cl", progress=False, **knobs)
        report = evaluate_closedloop(cfg)
        trace = np.asarray(report["runs"][0]["trace"])
        return float(trace[trace[:, 0] > 5.0, 3].mean()), report["config"]

    speed, config = settled()
    assert speed == pytest.approx(1.25 * v_curve, abs=0.5) and config["speed_scale"] == 1.25
    speed, config = settled(speed_scale=1.0)  # the flag wins over the checkpoint
    assert speed == pytest.approx(v_curve, abs=0.5) and config["speed_scale"] == 1.0


def test_closedloop_steers_by_the_checkpoints_steering_law_unless_given_one(tmp_path):
    from evaluation.closedloop import TrajectoryPilot
    from simulator.vehicle import VehicleConfig

    cp = np.stack([np.arange(8) * 3.0, np.zeros(8)], axis=1)
    md = default_metadata("bezier_no3d", hidden_size=16, extra={"output_scale": SCALE}).model_copy(
        update={"steering": "curvature"}
    )
    ckpt = tmp_path / "curvature.pt"
    save_checkpoint(ckpt, constant_model(md, cp))
    base = dict(checkpoint=ckpt, max_seconds=0.5, out=tmp_path / "cl", progress=False)
    assert evaluate_closedloop(ClosedLoopConfig(**base))["config"]["steering"] == "curvature"
    assert evaluate_closedloop(ClosedLoopConfig(**base, steering="pursuit"))["config"]["steering"] == "pursuit"
    assert TrajectoryPilot(md, VehicleConfig(), ClosedLoopConfig(**base)).params.steering == "curvature"
    plain = md.model_copy(update={"steering": None})
    assert TrajectoryPilot(plain, VehicleConfig(), ClosedLoopConfig(**base)).params.steering == "pursuit"


def test_closedloop_renders_as_the_checkpoint_was_trained_unless_told(tmp_path):
    cp = np.stack([np.arange(8) * 3.0, np.zeros(8)], axis=1)
    extra = {"output_scale": SCALE, "camera_supersample": 3}
    ckpt = tmp_path / "aa.pt"
    save_checkpoint(ckpt, constant_model(default_metadata("bezier_no3d", hidden_size=16, extra=extra), cp))
    base = dict(checkpoint=ckpt, max_seconds=0.2, out=tmp_path / "cl", progress=False)
    assert evaluate_closedloop(ClosedLoopConfig(**base))["config"]["supersample"] == 3
    assert evaluate_closedloop(ClosedLoopConfig(**base, supersample=1))["config"]["supersample"] == 1


def test_closedloop_drives_in_the_look_it_is_given(tmp_path):
    """A model that reads the pixels drives otherwise in another look, and the same look twice alike."""
    torch.manual_seed(0)
    ckpt = tmp_path / "random.pt"
    md = default_metadata("bezier_no3d", hidden_size=16, extra={"output_scale": SCALE})
    save_checkpoint(ckpt, build_model(md).eval())

    def trace(**looks) -> np.ndarray:
        cfg = ClosedLoopConfig(checkpoint=ckpt, max_seconds=1.5, out=tmp_path / "cl", progress=False, **looks)
        report = evaluate_closedloop(cfg)
        assert json.loads((tmp_path / "cl" / "report.json").read_text())["config"]["looks"] == cfg.looks
        return np.asarray(report["runs"][0]["trace"])[:, 4:]  # steer, throttle, brake

    plain, varied = trace(), trace(looks="varied", look_seed=3)
    assert plain.shape == varied.shape and np.abs(plain - varied).max() > 1e-4
    np.testing.assert_array_equal(trace(looks="varied", look_seed=3), varied)


def test_longevity_ends_each_run_at_its_first_boundary_failure(tmp_path):
    """Straight ahead at 50 m/s leaves the built-in circuit where its kilometre-long start straight ends:
    with until_failure the run stops at the first sample outside, with no lap before it; without, it goes on."""
    v_target, horizon, n = 50.0, 1.4, 7
    cp = np.stack([np.arange(n + 1) * v_target * horizon / n, np.zeros(n + 1)], axis=1)
    md = default_metadata("bezier_no3d", hidden_size=16, horizon_s=horizon, extra={"output_scale": SCALE})
    ckpt = tmp_path / "straight.pt"
    save_checkpoint(ckpt, constant_model(md, cp))
    base = dict(
        checkpoint=ckpt, max_seconds=45.0, laps=100, frame_rate=5.0, progress=False
    )  # a constant model: few frames
    longevity = evaluate_closedloop(ClosedLoopConfig(**base, until_failure=True, out=tmp_path / "lon"))
    plain = evaluate_closedloop(ClosedLoopConfig(**base, out=tmp_path / "plain"))
    s, run = longevity["summary"], longevity["runs"][0]["summary"]
    assert s["until_failure"] and s["laps_before_failure"] == 0 and s["runs_without_failure"] == 0
    assert run["failed_at_s"] == pytest.approx(run["sim_time_s"]) and 10.0 < run["failed_at_s"] < 45.0
    assert s["boundary_failures"] == 1 and s["crashes"] == 0
    assert 0 < s["bfs_m"] < 0.5  # stopped on the excursion's first sample, just over the limit
    # the same drive without the longevity stop goes on past that moment
    assert plain["runs"][0]["summary"]["sim_time_s"] > run["failed_at_s"] + 0.1
    assert "laps_before_failure" not in plain["summary"]
    report = json.loads((tmp_path / "lon" / "report.json").read_text())
    assert report["config"]["until_failure"] is True


@pytest.mark.parametrize("name", ["pilotnet", "cnn_lstm", "bezier_no3d", "bezier", "bezier_stream3d"])
def test_feature_window_equals_the_whole_window_forward(name):
    """Each frame encoded once, lazily (predictions on some frames only, as in DAgger's expert
    blocks), padded at the start and after a clear: the same output as the model on the whole window."""
    from evaluation.closedloop import FeatureWindow

    extra = {"conv3d_width": 0.25} if name == "bezier" else {}
    model = build_model(default_metadata(name, hidden_size=16, extra=extra)).eval()
    md = model.metadata
    c = md.context_length
    rng = np.random.default_rng(7)
    images = rng.integers(0, 256, (14, md.image_height, md.image_width, 3), dtype=np.uint8)
    window, seen, compared = FeatureWindow(model, c), [], 0
    for i, image in enumerate(images):
        if i == 9:  # a reset: the window starts again
            window.clear()
            seen = []
        window.add(image)
        seen = [*seen, image][-c:]
        if i % 3 == 1 or i in (0, 9):
            whole = torch.from_numpy(np.stack([seen[0]] * (c - len(seen)) + seen)[None])
            with torch.no_grad():
                want = model(model.normalise(whole))[0].numpy()
            np.testing.assert_allclose(window.predict(), want, rtol=1e-4, atol=1e-4)
            compared += 1
    assert compared == 7


def test_the_expert_pilot_drives_where_the_model_would_crash(tmp_path):
    """A model that only ever says 'straight ahead at 50 m/s' leaves the built-in circuit where its start
    straight ends; with --pilot expert the same checkpoint's output shape carries the expert's own
    trajectory instead, and the controller follows it through the corners after, on the racing line."""
    v_target, horizon, n = 50.0, 1.4, 7
    cp = np.stack([np.arange(n + 1) * v_target * horizon / n, np.zeros(n + 1)], axis=1)
    md = default_metadata("bezier_no3d", hidden_size=16, horizon_s=horizon, extra={"output_scale": SCALE})
    ckpt = tmp_path / "straight.pt"
    save_checkpoint(ckpt, constant_model(md, cp))
    base = dict(checkpoint=ckpt, max_seconds=30.0, frame_rate=20.0, progress=False)
    model = evaluate_closedloop(ClosedLoopConfig(**base, out=tmp_path / "model"))["summary"]
    expert = evaluate_closedloop(ClosedLoopConfig(**base, pilot="expert", out=tmp_path / "expert"))["summary"]
    print(f"straight model: {model['distance_m']:.0f} m, crashed {model['crashes']}; expert pilot: "
          f"{expert['distance_m']:.0f} m, {expert['boundary_failures']} failures, racing line "
          f"{expert['mean_raceline_distance_m']:.2f} m")  # fmt: skip
    assert model["pilot"] == "model" and model["boundary_failures"] >= 1
    assert expert["pilot"] == "expert" and expert["crashes"] == 0 and expert["boundary_failures"] == 0
    assert expert["distance_m"] > model["distance_m"] + 300 and expert["distance_m"] > 1500
    assert expert["mean_raceline_distance_m"] < 1.5  # the expert's line, 1 m inside: near the racing line
    assert expert["model_ms_p50"] is None  # no model ran
    report = json.loads((tmp_path / "expert" / "report.json").read_text())
    assert report["config"]["pilot"] == "expert" and report["config"]["expert_margin_m"] == 1.0


def test_the_expert_pilot_needs_a_trajectory_model(checkpoints, tmp_path):
    _, _, paths = checkpoints
    with pytest.raises(UsageError, match=r"--pilot expert .* waypoint or Bézier"):
        evaluate_closedloop(ClosedLoopConfig(checkpoint=paths[0], pilot="expert", out=tmp_path / "x", progress=False))


@given(
    st.lists(st.floats(-40.0, 40.0).filter(lambda y: abs(y) > 10.5), min_size=1, max_size=20),
    st.floats(0.0, 2.0),
    st.lists(st.floats(-9.9, 9.9), max_size=10),
)
def test_the_sharp_corner_turn_ratio_is_the_share_of_the_labels_side_reached(sides, k, gentle):
    """A model whose paths end k times as far to the side as the labels' scores k; windows that end less
    than 10 m to the side do not count, whatever the model does there."""
    from evaluation.openloop import corner_turn_ratio

    ends = np.array(sides + gentle)
    true = np.zeros((len(ends), 5, 2))
    true[:, -1, 1] = ends
    pred = true.copy()
    pred[:, -1, 1] *= k
    pred[len(sides) :, -1, 1] = -50.0  # wild in the gentle windows: ignored
    ratio, n = corner_turn_ratio(pred, true)
    assert n == len(sides)
    assert ratio == pytest.approx(k, abs=1e-9)
    assert corner_turn_ratio(pred[len(sides) :], true[len(sides) :]) == (None, 0)
