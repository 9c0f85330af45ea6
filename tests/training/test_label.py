"""Labelling a simulator recording: labels agree with the simulator's ground truth (≤ 5 cm mean)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import CubicSpline

from protocol.errors import UsageError
from training.collect import CollectConfig, collect
from training.dataset import LabelledDataset
from training.label import label


def truth_labels(ds: LabelledDataset) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth future positions (ego frame at the frame's true time, left = −right of the
    simulator's state) from the truth sidecars, and the frames' true session times."""
    k = ds.arrays["positions"].shape[1]
    gt = np.zeros_like(ds.arrays["positions"], dtype=np.float64)
    t_true = np.zeros(len(ds))
    for ri, rp in enumerate(ds.manifest["recordings"]):
        tr = np.load(rp.replace(".mcap", ".truth.npz"))
        sel = np.flatnonzero(ds.arrays["recording"] == ri)
        j = np.searchsorted(tr["mono_ns"], ds.arrays["capture_ns"][sel])
        assert np.array_equal(tr["mono_ns"][j], ds.arrays["capture_ns"][sel])
        ep = tr["episode"][j]
        for e in np.unique(ep):
            m = tr["episode"] == e
            spline = CubicSpline(tr["session_time"][m], tr["position"][m], axis=0)
            fs, jj = sel[ep == e], j[ep == e]
            t0 = tr["session_time"][jj]
            times = t0[:, None] + np.linspace(0, ds.horizon_s, k)[None]
            rel = spline(times.ravel()).reshape(*times.shape, 3) - tr["position"][jj][:, None]
            f, left = tr["forward"][jj], -tr["right"][jj]
            gt[fs] = np.stack([np.einsum("nkd,nd->nk", rel, f), np.einsum("nkd,nd->nk", rel, left)], -1)
            t_true[fs] = t0
    return gt, t_true


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    root = tmp_path_factory.mktemp("rec")
    cfg = CollectConfig(out=root / "rec", sessions=2, seconds=9.0, frame_rate=30.0, perturb_every_s=3.0, seed=3,
                        progress=False)  # fmt: skip
    summary = collect(cfg)
    return root, summary


def test_labels_match_simulator_ground_truth(recorded):
    root, summary = recorded
    assert all(s["dropped"]["frame"] == 0 for s in summary["sessions"])
    manifest = label(sorted((root / "rec").glob("*.mcap")), root / "ds", progress=False)
    assert manifest["counts"]["train"] > 0 and manifest["counts"]["val"] > 0
    ds = LabelledDataset.open(root / "ds")
    gt, t_true = truth_labels(ds)
    err = np.linalg.norm(ds.arrays["positions"] - gt, axis=-1)
    assert err.mean() <= 0.05, err.mean()
    assert np.quantile(err, 0.99) <= 0.25
    # frame times recovered from the datagrams' clock (the frames carry no session time)
    assert np.abs(ds.arrays["session_time"] - t_true).max() < 1e-3
    # handedness: steering left (+, the Telemetry convention) bends the near path to +y (left)
    steer = ds.arrays["controls"][:, 0]
    hard = np.abs(steer) > 0.3
    assert hard.sum() >= 5
    agree = np.mean(np.sign(ds.arrays["positions"][hard, 12, 1]) == np.sign(steer[hard]))
    assert agree >= 0.9, agree  # (steering transients: the wheels lag the command)
    # label velocity at t=0 is the car's velocity, mostly along +x (small side slip)
    v0 = ds.arrays["velocities"][:, 0]
    np.testing.assert_allclose(np.linalg.norm(v0, axis=1), ds.arrays["speed"], rtol=1e-3, atol=1e-3)
    assert np.all(v0[:, 0] > 0.9 * ds.arrays["speed"])
    # split by recording
    assert set(ds.arrays["recording"][ds.window_ends("val", 5)]).isdisjoint(
        ds.arrays["recording"][ds.window_ends("train", 5)]
    )


def test_label_errors(tmp_path):
    with pytest.raises(UsageError, match="does not exist"):
        label([tmp_path / "missing.mcap"], tmp_path / "ds", progress=False)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file at all")
    with pytest.raises(UsageError, match="MCAP"):
        label([bad], tmp_path / "ds", progress=False)
