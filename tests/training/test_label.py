"""Labelling a simulator recording: labels agree with the simulator's ground truth (≤ 5 cm mean)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import CubicSpline

from protocol.errors import UsageError
from training.collect import CollectConfig, collect
from training.dataset import LabelledDataset
from training.label import label


def truth_labels(ds: LabelledDataset, span_of=None) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth future positions (ego frame at the frame's true time, left = −right of the
    simulator's state) from the truth sidecars, and the frames' true session times; ``span_of``
    (recording index → seconds of the recording the labels cover) defaults to the horizon."""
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
            span = ds.horizon_s if span_of is None else span_of(ri)
            times = t0[:, None] + np.linspace(0, span, k)[None]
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


def test_retimed_labels_are_the_recorded_path_at_the_target_pace(recorded):
    """--retime-speed 1.0 on sessions the expert drove at 0.8–1.0 of its pace: each label spans
    horizon / speed_scale of its recording, velocities scaled by 1 / speed_scale."""
    root, _ = recorded
    recordings = sorted((root / "rec").glob("*.mcap"))
    label(recordings, root / "ds_plain", progress=False)
    plain = LabelledDataset.open(root / "ds_plain")
    manifest = label(recordings, root / "ds_fast", progress=False, retime_speed=1.0)
    assert manifest["retime_speed"] == 1.0
    scales = [float(m["speed_scale"]) for m in manifest["recording_metadata"]]
    assert all(0.8 <= x < 1.0 for x in scales), scales
    ds = LabelledDataset.open(root / "ds_fast")
    gt, _ = truth_labels(ds, span_of=lambda ri: ds.horizon_s / scales[ri])
    err = np.linalg.norm(ds.arrays["positions"] - gt, axis=-1)
    assert err.mean() <= 0.05, err.mean()
    v0 = ds.arrays["velocities"][:, 0]
    np.testing.assert_allclose(np.linalg.norm(v0, axis=1), ds.arrays["speed"], rtol=1e-3, atol=1e-3)
    # the same frames reach further, so fewer of them have the longer span covered
    assert len(ds) < len(plain)
    reach = np.linalg.norm(ds.arrays["positions"][:, -1], axis=-1).mean()
    assert reach > 1.05 * np.linalg.norm(plain.arrays["positions"][:, -1], axis=-1).mean()


def test_retiming_needs_the_speed_scale() -> None:
    from training.label import retime_factor

    assert retime_factor({"speed_scale": "0.8"}, 1.0) == pytest.approx(1.25)
    assert retime_factor({}, None) == 1.0
    with pytest.raises(UsageError, match="speed_scale in the recording's metadata"):
        retime_factor({}, 1.0, "x.mcap")
    with pytest.raises(UsageError, match="not positive"):
        retime_factor({"speed_scale": "0"}, 1.0, "x.mcap")


def test_label_errors(tmp_path):
    with pytest.raises(UsageError, match="does not exist"):
        label([tmp_path / "missing.mcap"], tmp_path / "ds", progress=False)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file at all")
    with pytest.raises(UsageError, match="MCAP"):
        label([bad], tmp_path / "ds", progress=False)


# ---- the display delay (docs/game-host.md section 8) ----

T0_NS = 5_000_000_000  # the agent clock at session time 0 (the synthetic recording's exact clock)


def _weave(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A car weaving along +x at a speed that grows: world position and unit forward (y up)."""
    pos = np.stack([20.0 * t + 1.5 * t**2, np.zeros_like(t), 4.0 * np.sin(0.9 * t)], axis=1)
    vel = np.stack([20.0 + 3.0 * t, np.zeros_like(t), 3.6 * np.cos(0.9 * t)], axis=1)
    return pos, vel / np.linalg.norm(vel, axis=1, keepdims=True)


def _write_weave(path, delay_ms: float | None, stamp_ms: float | None) -> np.ndarray:
    """60 Hz telemetry of ``_weave`` received with no delay, 30 Hz frames grabbed 5 ms after each
    game frame. ``stamp_ms``: the frames carry the session time the agent would stamp (grab time
    minus that delay), else none. Returns the grab times (session seconds)."""
    from protocol.messages import FrameMeta, Telemetry, Vec3
    from protocol.recording import RecordingWriter

    meta = {} if delay_ms is None else {"display_delay_ms": delay_ms}
    w = RecordingWriter(path, metadata=meta)
    t_tel = np.arange(0, 6.0, 1 / 60)
    pos, fwd = _weave(t_tel)
    up = np.array([0.0, 1.0, 0.0])
    for t, p, f in zip(t_tel, pos, fwd, strict=True):
        r = np.cross(f, up)
        w.write_telemetry(Telemetry(receive_time_ns=T0_NS + round(t * 1e9), session_time=float(t),
                                    position=Vec3(x=p[0], y=p[1], z=p[2]), forward=Vec3(x=f[0], y=f[1], z=f[2]),
                                    right=Vec3(x=r[0], y=r[1], z=r[2]), session_uid=7))  # fmt: skip
    t_grab = np.arange(0.2, 4.0, 1 / 30) + 0.005
    img = np.zeros((4, 8, 3), np.uint8)
    for i, t in enumerate(t_grab):
        st = None if stamp_ms is None else float(t - stamp_ms / 1e3)
        m = FrameMeta(frame_id=i, capture_time_ns=T0_NS + round(t * 1e9), session_time=st, width=8, height=4)
        w.write_frame(m, img)
    w.close()
    return t_grab


def _truth(times: np.ndarray, horizon_s: float, k: int) -> np.ndarray:
    """Future positions over the horizon in the ego frame (x forward, y left) at ``times``, exactly."""
    p0, f0 = _weave(times)
    left = -np.cross(f0, np.array([0.0, 1.0, 0.0]))
    fut = times[:, None] + np.linspace(0, horizon_s, k)[None]
    rel = _weave(fut.ravel())[0].reshape(*fut.shape, 3) - p0[:, None]
    return np.stack([np.einsum("nkd,nd->nk", rel, f0), np.einsum("nkd,nd->nk", rel, left)], -1)


def test_display_delay_from_metadata_shifts_labels_once(tmp_path):
    from training.label import label_recording

    delay, h, k = 33.0, 1.4, 30
    t_grab = _write_weave(tmp_path / "plain.mcap", None, None)
    _write_weave(tmp_path / "delayed.mcap", delay, None)  # frames without a session time: the labeller shifts
    _write_weave(tmp_path / "stamped.mcap", delay, delay)  # the agent already shifted them: used as stamped
    plain, delayed, stamped = (
        label_recording(tmp_path / f"{n}.mcap", h, k, (4, 8)) for n in ("plain", "delayed", "stamped")
    )
    # the same frames in each (frames whose horizon the telemetry covers)
    assert np.array_equal(plain["capture_ns"], delayed["capture_ns"])
    assert np.array_equal(plain["capture_ns"], stamped["capture_ns"])
    grab = (plain["capture_ns"] - T0_NS) / 1e9
    assert np.isin(plain["capture_ns"], T0_NS + np.round(t_grab * 1e9).astype(np.int64)).all()
    # frame times: the grab's session time, and exactly 33 ms earlier with the metadata (not 66)
    np.testing.assert_allclose(plain["session_time"], grab, atol=1e-6)
    np.testing.assert_allclose(plain["session_time"] - delayed["session_time"], delay / 1e3, atol=1e-6)
    np.testing.assert_allclose(stamped["session_time"], delayed["session_time"], atol=1e-9)
    # labels: the analytic future of the state the frame shows (grab − delay), within the spline's error
    for out, shift in ((plain, 0.0), (delayed, delay / 1e3), (stamped, delay / 1e3)):
        err = np.abs(out["positions"] - _truth(grab - shift, h, k)).max()
        assert err < 2e-3, (shift, err)
    # and the shift matters: the unshifted labels are far from the delayed truth
    assert np.abs(plain["positions"] - _truth(grab - delay / 1e3, h, k)).max() > 0.05


def test_display_delay_metadata_errors(tmp_path):
    from training.label import display_delay_s

    assert display_delay_s({}) == 0.0
    assert display_delay_s({"display_delay_ms": "33.0"}) == pytest.approx(0.033)
    with pytest.raises(UsageError, match="not a number"):
        display_delay_s({"display_delay_ms": "abc"})
    with pytest.raises(UsageError, match="outside"):
        display_delay_s({"display_delay_ms": "-5"})
