"""DAgger: fork labels equal the path the expert really drives; a dagger dataset trains together
with other data; datasets that disagree are refused by name."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from protocol.errors import UsageError
from simulator.expert import ExpertConfig, ExpertDriver
from simulator.track import RACELINE_MARGIN
from simulator.world import SimConfig, Simulator
from training.dagger import DaggerConfig, dagger, expert_label
from training.dataset import ConcatFrames, LabelledDataset, synthetic_dataset
from training.train import TrainConfig, train

SHIPPED = Path(__file__).resolve().parents[2] / "inference_server" / "checkpoints" / "bezier_no3d.pt"


def test_fork_label_is_the_path_the_expert_then_drives():
    sim = Simulator(SimConfig(), seed=1)
    expert = ExpertDriver(sim.track, sim.config.vehicle)
    st = sim.reset(progress=900.0, lateral=1.5, heading=0.05, speed=35.0)  # off the line: a recovery
    for _ in range(20):
        st = sim.step(*expert.control(st))
    label = expert_label(sim, ExpertDriver(sim.track, sim.config.vehicle), 1.4, 60)
    assert np.allclose(label["positions"][0], 0.0, atol=1e-6)
    # now really drive on with a fresh expert and express the path in the ego frame at the label's instant
    f = st.forward[[0, 2]]
    axes = np.stack([f, [f[1], -f[0]]], 1)
    origin, t0 = st.xz.copy(), st.time
    expert.reset()
    times, ego = [0.0], [np.zeros(2)]
    while st.time - t0 < 1.4 - 1e-9:
        st = sim.step(*expert.control(st))
        times.append(st.time - t0)
        ego.append((st.xz - origin) @ axes)
    want = np.stack([np.interp(np.linspace(0, 1.4, 60), times, np.asarray(ego)[:, k]) for k in range(2)], 1)
    travelled = float(np.linalg.norm(want[-1]))
    assert travelled > 40  # it really drove ~50 m
    assert np.abs(label["positions"] - want).max() < 0.05  # cubic vs linear interpolation of the same path
    speed = np.linalg.norm(label["velocities"], axis=1)
    assert abs(speed[-1] - st.speed) < 0.5


def test_expert_paced_label_starts_at_the_experts_target_speed():
    """A car well below the expert's pace on a straight: the current-pace label gains a few m/s in
    1.4 s, the expert-paced one starts at the expert's target and its path leaves in the same direction."""
    sim = Simulator(SimConfig(), seed=1)
    expert = ExpertDriver(sim.track, sim.config.vehicle)
    st = sim.reset(progress=300.0, speed=45.0)
    for _ in range(10):
        st = sim.step(*expert.control(st))
    target = ExpertDriver(sim.track, sim.config.vehicle).target_speed(st)
    assert target > st.speed + 20  # the premise: a slow car on a fast piece of track
    own = expert_label(sim, ExpertDriver(sim.track, sim.config.vehicle), 1.4, 60)
    paced = expert_label(sim, ExpertDriver(sim.track, sim.config.vehicle), 1.4, 60, "expert")
    assert sim.state.speed == st.speed  # labelling never moves the world
    assert np.linalg.norm(own["velocities"][0]) == pytest.approx(st.speed, abs=0.05)
    assert np.linalg.norm(paced["velocities"][0]) == pytest.approx(target, abs=0.05)
    assert np.linalg.norm(own["velocities"][-1]) < target - 15  # the expert gains only ~13 m/s from here
    assert np.linalg.norm(paced["positions"][-1]) > 1.3 * np.linalg.norm(own["positions"][-1])
    heading = [p["positions"][5] / np.linalg.norm(p["positions"][5]) for p in (own, paced)]
    assert float(heading[0] @ heading[1]) > 0.999
    assert np.array_equal(paced["controls"], own["controls"])  # the command is for the car as it is


def test_inset_label_keeps_the_car_on_the_inset_line():
    """A car driven on the line kept 1 m further inside, up to where the racing line rides close to
    a limit: the inset expert's label keeps that room all through the horizon, the plain expert's
    heads back out towards the limit."""
    sim = Simulator(SimConfig(), seed=1)
    tr = sim.track
    s_line, lat_line, _ = tr.centre.project(tr.raceline.xy)
    s_widest = float(s_line[np.argmax(np.abs(lat_line))])
    inset = ExpertDriver(tr, sim.config.vehicle, ExpertConfig(line_margin_m=1.0))
    st = sim.reset(progress=s_widest - 200.0, speed=None)
    while tr.progress(st.xz[None])[0] < s_widest - 40.0:  # settle onto the inset line
        st = sim.step(*inset.control(st))
    labels = {
        "plain": expert_label(sim, ExpertDriver(tr, sim.config.vehicle), 1.4, 60),
        "inset": expert_label(sim, inset, 1.4, 60),
    }
    f = st.forward[[0, 2]]
    back = np.stack([f, [f[1], -f[0]]])  # ego (forward, left) → world (x, z)
    room = {}
    for name, label in labels.items():  # the label's path in the world: distance to the nearer limit
        _, lat, idx = tr.centre.project(st.xz + label["positions"] @ back)
        room[name] = np.minimum(tr.w_left[idx] - lat, lat + tr.w_right[idx])
    assert room["plain"].min() < RACELINE_MARGIN + 0.3  # the premise: the racing line rides close to a limit
    assert room["inset"].min() > RACELINE_MARGIN + 1.0 - 0.3
    assert np.linalg.norm(labels["inset"]["velocities"][0]) == pytest.approx(st.speed, abs=0.05)


def test_concat_frames_reads_like_one_array():
    rng = np.random.default_rng(0)
    a, b = rng.integers(0, 255, (7, 2, 3, 3), np.uint8), rng.integers(0, 255, (5, 2, 3, 3), np.uint8)
    both = ConcatFrames([a, b])
    ref = np.concatenate([a, b])
    idx = rng.integers(0, 12, 40)
    assert len(both) == 12 and both.shape == ref.shape
    assert np.array_equal(both[idx], ref[idx]) and np.array_equal(both[np.int64(8)], ref[8])


@pytest.mark.skipif(not SHIPPED.is_file(), reason="shipped checkpoint missing")
def test_dagger_dataset_trains_together_with_expert_data(tmp_path):
    out = tmp_path / "dg"
    manifest = dagger(DaggerConfig(checkpoint=SHIPPED, out=out, sessions=2, seconds=1.0, seed=4, progress=False))
    assert manifest["num_frames"] == 120 and manifest["counts"] == {"train": 60, "val": 60}
    ds = LabelledDataset.open(out)
    assert np.allclose(ds.arrays["positions"][:, 0], 0.0, atol=1e-5)
    steps = np.diff(ds.arrays["positions"], axis=1)  # consecutive label points ≈ speed × Δt apart
    gap = np.linalg.norm(steps, axis=2).mean(1)
    assert np.allclose(gap, ds.arrays["speed"] * 1.4 / 59, rtol=0.25, atol=0.3)
    info = manifest["recording_metadata"]
    assert sum(r["model_frames"] for r in info) > 0

    # a synthetic dataset with the same shape of labels, read with the dagger data as one
    other = synthetic_dataset(tmp_path / "syn", num_recordings=2, frames_per_recording=40, seed=1)
    mf = json.loads((other / "manifest.json").read_text())
    mf["frame_rate_hz"] = manifest["frame_rate_hz"]
    (other / "manifest.json").write_text(json.dumps(mf))
    both = LabelledDataset.open_all([other, out])
    assert len(both) == 200
    assert both.val_recordings() == [1, 3]  # each part keeps its own split, renumbered
    assert len(np.unique(both.arrays["segment"])) == len(np.unique(ds.arrays["segment"])) + 2
    s = train(
        TrainConfig(model="bezier_no3d", data=[other, out], out=tmp_path / "t", epochs=1, max_steps=2,
                    batch_size=8, train_limit=16, val_limit=8, progress=False)
    )  # fmt: skip
    assert len(s["step_losses"]) == 2 and all(math.isfinite(v) for v in s["step_losses"])


def test_datasets_that_disagree_are_refused(tmp_path):
    a = synthetic_dataset(tmp_path / "a", num_recordings=2, frames_per_recording=10)
    b = synthetic_dataset(tmp_path / "b", num_recordings=2, frames_per_recording=10, horizon_s=2.0)
    with pytest.raises(UsageError, match="horizon_s"):
        LabelledDataset.open_all([a, b])


def test_dagger_refuses_bad_input(tmp_path):
    with pytest.raises(UsageError, match="does not exist"):
        dagger(DaggerConfig(checkpoint=tmp_path / "none.pt", out=tmp_path / "o", progress=False))
    if SHIPPED.is_file():
        with pytest.raises(UsageError, match="no training session"):
            dagger(DaggerConfig(checkpoint=SHIPPED, out=tmp_path / "o", sessions=1, val_sessions=1, progress=False))


def test_dagger_cli_writes_expert_paced_labels(tmp_path):
    from tests.launcher.cli_helpers import run_cli

    out = tmp_path / "paced"
    r = run_cli(
        "dagger", str(SHIPPED), "--out", str(out), "--sessions", "1", "--val-sessions", "0", "--seconds", "0.5",
        "--speed-min", "1.0", "--label-speed", "expert", "--label-margin", "0.8", "--pursuit-origin", "0.05",
        "--steering", "curvature", "--supersample", "2", "--no-progress",
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["camera_supersample"] == 2.0 and manifest["camera_hfov_deg"] == 80.0  # as `label` writes it
    assert manifest["label_speed"] == "expert"
    assert manifest["label_margin_m"] == 0.8
    assert manifest["pursuit_origin_s"] == 0.05  # the recipe names the pilot's controller
    assert (manifest["steering"], manifest["curvature_preview_s"]) == ("curvature", 0.15)
    ds = LabelledDataset.open(out)
    start = np.linalg.norm(ds.arrays["velocities"][:, 0], axis=1)
    # the session starts at 40 m/s on a piece of the circuit the expert takes faster: the labels start at its pace
    assert np.all(np.abs(start - ds.arrays["speed"]) > 1.0)


def test_a_session_starts_inside_its_range_at_the_experts_speed():
    from training.dagger import session_start

    sim = Simulator(SimConfig(track="builtin"), seed=0)
    tr = sim.track
    expert = ExpertDriver(tr, sim.config.vehicle, ExpertConfig())
    for fraction in (0.0, 0.5, 0.999):
        st = session_start(sim, expert, fraction, (2500.0, 2950.0))
        at = float(tr.raceline_progress[int(tr.raceline.project(st.xz[None])[2][0])])
        assert at == pytest.approx(2500.0 + fraction * 450.0, abs=2.0)
        # the straight before the 3.1 km corner: the expert is at 265–292 km/h there, not the 40 m/s default
        assert st.speed == pytest.approx(expert.target_speed(st), rel=0.02) and st.speed > 70.0
    assert session_start(sim, expert, 0.5, None).speed == pytest.approx(40.0)


def test_dagger_cli_start_range(tmp_path):
    from tests.launcher.cli_helpers import assert_usage_error, run_cli

    out = tmp_path / "focused"
    args = ("dagger", str(SHIPPED), "--out", str(out), "--sessions", "1", "--val-sessions", "0", "--no-progress")
    assert_usage_error(run_cli(*args, "--start-between", "2950", "2500"), "start_m", "from < to")
    assert not out.exists()
    r = run_cli(*args, "--seconds", "0.5", "--start-between", "2500", "2950")
    assert r.returncode == 0, r.stderr
    assert json.loads((out / "manifest.json").read_text())["start_m"] == [2500.0, 2950.0]
    assert LabelledDataset.open(out).arrays["speed"][0] > 70.0  # started at the expert's pace
