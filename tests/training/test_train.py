"""Training: every configuration learns on a tiny generated dataset; mirror augmentation; resume; dataset windows."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
import torch

from inference_server.models.registry import CONFIGURATION_NAMES, load_checkpoint
from protocol import bezier
from protocol.errors import UsageError
from training import augment
from training.dataset import LabelledDataset, synthetic_dataset
from training.train import TrainConfig, train


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return synthetic_dataset(tmp_path_factory.mktemp("ds") / "tiny", num_recordings=2, frames_per_recording=24)


@pytest.mark.parametrize("name", CONFIGURATION_NAMES)
def test_each_configuration_loss_decreases(tiny, tmp_path, name):
    heavy = name in ("waypoint", "bezier")
    cfg = TrainConfig(
        model=name, data=tiny, out=tmp_path / name, epochs=100, batch_size=4 if heavy else 8,
        max_steps=8 if heavy else 12, train_limit=8, lr=2e-3, schedule="constant", mirror=0.0, jitter=0.0,
        progress=False, val_limit=8, hidden_size=32 if heavy else None, extra_calls=6 if name == "bezier" else None,
        conv3d_width=0.25 if heavy else None,
    )  # fmt: skip
    s = train(cfg)
    losses = s["step_losses"]
    assert len(losses) == cfg.max_steps
    k = 3
    assert np.mean(losses[-k:]) < 0.8 * np.mean(losses[:k]), losses
    model = load_checkpoint(s["best"])
    assert model.metadata.horizon_s == pytest.approx(1.4)
    rows = list(csv.DictReader((tmp_path / name / "log.csv").open()))
    assert rows and float(rows[-1]["val_loss"]) > 0


def test_resume_continues(tiny, tmp_path):
    base = dict(model="bezier_no3d", data=tiny, out=tmp_path / "r", batch_size=8, train_limit=8, progress=False,
                val_limit=8)  # fmt: skip
    s1 = train(TrainConfig(epochs=1, **base))
    s2 = train(TrainConfig(epochs=2, resume=True, **base))
    assert s2["steps"] == 2 * s1["steps"]
    assert s2["epochs_done"] == 1
    rows = list(csv.DictReader((tmp_path / "r" / "log.csv").open()))
    assert [int(r["epoch"]) for r in rows] == [0, 1]
    with pytest.raises(UsageError, match="resume"):
        train(TrainConfig(epochs=1, resume=True, **{**base, "out": tmp_path / "none"}))


def test_a_fine_tune_does_not_inherit_the_speed_calibration_of_its_init(tiny, tmp_path):
    from training.export import export

    base = dict(model="bezier_no3d", data=tiny, batch_size=8, train_limit=8, max_steps=1, progress=False, val_limit=8)
    first = train(TrainConfig(out=tmp_path / "a", **base))["best"]
    export(Path(first), tmp_path / "x", [], half=True, speed_scale=1.2)
    assert load_checkpoint(tmp_path / "x" / "best.half.pt").metadata.speed_scale == 1.2
    tuned = train(TrainConfig(out=tmp_path / "b", init=tmp_path / "x" / "best.half.pt", **base))["best"]
    assert load_checkpoint(tuned).metadata.speed_scale == 1.0


def test_bad_data_path(tmp_path):
    with pytest.raises(UsageError, match="does not exist"):
        train(TrainConfig(model="pilotnet", data=tmp_path / "nothing", progress=False))
    (tmp_path / "empty").mkdir()
    with pytest.raises(UsageError, match="no manifest"):
        train(TrainConfig(model="pilotnet", data=tmp_path / "empty", progress=False))


def _arc(kappa: float, v: float = 40.0, n: int = 60, horizon: float = 1.4) -> np.ndarray:
    t = np.linspace(0, horizon, n)
    h = kappa * v * t
    return np.stack([np.sin(h) / kappa, (1 - np.cos(h)) / kappa], -1)


def test_mirrored_sample_label_is_mirrored_label(tiny):
    ds = LabelledDataset.open(tiny)
    ends = ds.window_ends("train", 5)[:4]
    b = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in ds.batch(ends, 5).items()}
    mask = torch.tensor([True, False, True, False])
    m = augment.mirror(b, mask)
    assert torch.equal(m["frames"][0], b["frames"][0].flip(2))  # (C, H, W, 3): width flipped
    assert torch.equal(m["frames"][1], b["frames"][1])
    torch.testing.assert_close(m["positions"][0, :, 1], -b["positions"][0, :, 1])
    torch.testing.assert_close(m["positions"][0, :, 0], b["positions"][0, :, 0])
    torch.testing.assert_close(m["controls"][0, 0], -b["controls"][0, 0])
    torch.testing.assert_close(m["controls"][0, 1:], b["controls"][0, 1:])
    torch.testing.assert_close(m["positions"][1], b["positions"][1])
    # the mirror of a left arc is the right arc of the same curvature, and the Bézier fit follows
    left, right = _arc(0.02), _arc(-0.02)
    lab = {
        "positions": torch.tensor(left[None], dtype=torch.float32),
        "velocities": torch.zeros(1, 60, 2),
        "bezier": torch.tensor(bezier.fit(left, 7)[None], dtype=torch.float32),
        "controls": torch.tensor([[0.3, 0.5, 0.0]]),
    }
    mir = augment.mirror_labels(lab, torch.tensor([True]))
    np.testing.assert_allclose(mir["positions"][0].numpy(), right, atol=1e-4)
    np.testing.assert_allclose(mir["bezier"][0].numpy(), bezier.fit(right, 7), atol=1e-3)


def test_windows_never_straddle_recordings_and_split_by_recording(tiny):
    ds = LabelledDataset.open(tiny)
    rec = ds.arrays["recording"]
    for split in ("train", "val"):
        ends = ds.window_ends(split, 5)
        assert len(ends)
        assert np.all(rec[ends] == rec[ends - 4])
    tr, va = ds.window_ends("train", 5), ds.window_ends("val", 5)
    assert not set(rec[tr]) & set(rec[va])


def test_colour_jitter_keeps_range():
    x = torch.rand(3, 5, 3, 66, 200)
    y = augment.colour_jitter(x, 0.3)
    assert y.min() >= 0 and y.max() <= 1 and not torch.equal(x, y)


@pytest.mark.parametrize("name", ["cnn_lstm", "bezier_no3d", "bezier"])
def test_run_forward_equals_window_forward(tiny, name):
    """Runs of consecutive windows share frames; the outputs equal those of independent windows."""
    from inference_server.models.registry import build_model, default_metadata
    from training.train import RunForward

    extra = {"conv3d_width": 0.25, "extra_calls": 4} if name == "bezier" else {}
    model = build_model(default_metadata(name, hidden_size=16, extra=extra)).eval()
    ds = LabelledDataset.open(tiny)
    c, run = 5, 4
    starts = ds.run_starts("train", c, run)[:2]
    rb = ds.run_batch(starts, c, run)
    ends = (starts[:, None] + np.arange(run)[None]).ravel()
    wb = ds.batch(ends, c)
    np.testing.assert_array_equal(rb["positions"], wb["positions"])
    with torch.no_grad():
        x_runs = augment.to_model_input(torch.from_numpy(rb["frames"]), model.input_mean, model.input_std)
        x_win = augment.to_model_input(torch.from_numpy(wb["frames"]), model.input_mean, model.input_std)
        torch.testing.assert_close(RunForward(model, run)(x_runs), model(x_win), rtol=1e-4, atol=1e-4)


def test_a_run_killed_mid_epoch_resumes_where_it_stood(tiny, tmp_path):
    """A real process killed (SIGKILL) after a mid-epoch checkpoint; --resume ends with the weights of a run
    never interrupted (no random augmentation, one thread), and the log counts the whole run's time."""
    import signal
    import subprocess
    import time

    from tests.launcher.cli_helpers import CLI
    from tests.net_helpers import wait_for

    def argv(out, *extra):
        return [*CLI, "train", "bezier_no3d", "--data", str(tiny), "--out", str(out), "--epochs", "1",
                "--batch-size", "4", "--train-limit", "64", "--val-limit", "8", "--mirror", "0", "--jitter", "0",
                "--threads", "1", "--no-progress", *extra]  # fmt: skip

    ref = subprocess.run(
        argv(tmp_path / "ref", "--checkpoint-minutes", "0"), capture_output=True, text=True, timeout=300
    )
    assert ref.returncode == 0, ref.stderr
    out = tmp_path / "cut"
    proc = subprocess.Popen(
        argv(out, "--checkpoint-minutes", "0.0001"), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )

    def mid_epoch_nb() -> int:
        try:
            state = torch.load(out / "last.pt", map_location="cpu", weights_only=False)
        except (FileNotFoundError, EOFError, RuntimeError):
            return 0
        return int((state.get("mid_epoch") or {}).get("nb", 0))

    try:
        assert wait_for(lambda: mid_epoch_nb() >= 3 or proc.poll() is not None, 120, every_s=0.02)
        assert proc.poll() is None, "the run ended before it could be cut"
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    cut_at = mid_epoch_nb()
    assert 3 <= cut_at < 16
    time.sleep(0.1)
    resumed = subprocess.run(argv(out, "--resume"), capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    a = torch.load(tmp_path / "ref" / "last.pt", map_location="cpu", weights_only=False)
    b = torch.load(out / "last.pt", map_location="cpu", weights_only=False)
    assert a["step"] == b["step"] == 16 and "mid_epoch" not in b
    for k, v in a["state_dict"].items():
        torch.testing.assert_close(b["state_dict"][k], v, rtol=1e-4, atol=1e-6, msg=f"{k} after resuming at {cut_at}")
    rows = list(csv.DictReader((out / "log.csv").open()))
    assert [int(r["epoch"]) for r in rows] == [0]
    assert float(rows[0]["elapsed_s"]) >= float(b["elapsed_s"]) - 1e-6 > 0


def test_corner_weight_draws_sharp_corners_that_many_times_as_often(tiny):
    """A run whose windows all end in a sharp corner is drawn 1 + W times as often as a straight one, a
    run half in one 1 + W/2 times; uniform without a weight."""
    from training.dataset import sharp_corners
    from training.train import corner_draw_probabilities

    ds = LabelledDataset.open(tiny)
    ds.arrays["positions"] = ds.arrays["positions"].copy()
    n, run = len(ds.arrays["positions"]), 2
    ds.arrays["positions"][:, -1, 1] = np.where(np.arange(n) % 4 < 2, 12.0, 3.0)  # frames 0, 1 sharp; 2, 3 not …
    assert sharp_corners(ds.arrays["positions"]).sum() == (np.arange(n) % 4 < 2).sum()
    starts = np.array([0, 1, 2, 4])  # all sharp, half, none, all
    p = corner_draw_probabilities(ds, starts, run, weight=4.0)
    assert p.sum() == pytest.approx(1.0)
    assert p / p[2] == pytest.approx([5.0, 3.0, 1.0, 5.0])
    assert corner_draw_probabilities(ds, starts, run, weight=0.0) == pytest.approx(np.full(4, 0.25))


def test_a_corner_weighted_run_trains_and_names_its_weight(tiny, tmp_path):
    base = dict(model="bezier_no3d", data=tiny, batch_size=8, train_limit=16, progress=False, val_limit=8)
    summary = train(TrainConfig(out=tmp_path / "w", epochs=1, corner_weight=3.0, **base))
    assert summary["steps"] >= 1
    assert "corner_weight=3" in load_checkpoint(summary["best"]).metadata.training["recipe"]
    with pytest.raises(ValueError, match="corner_weight"):
        TrainConfig(out=tmp_path / "bad", corner_weight=-1.0, **base)
