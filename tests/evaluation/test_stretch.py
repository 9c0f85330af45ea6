"""`deepracing evaluate-stretch`: the model's prediction against the expert's own path, frame by frame,
with the expert driving the real simulator."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from evaluation.stretch import EXPERT_BGR, MODEL_BGR, VIEW_SCALE, StretchConfig, evaluate_stretch
from inference_server.models.base import save_checkpoint
from inference_server.models.registry import default_metadata
from tests.evaluation.test_evaluation import SCALE, constant_model
from tests.launcher.cli_helpers import assert_usage_error, run_cli

SHIPPED = Path(__file__).resolve().parents[2] / "inference_server" / "checkpoints" / "bezier_no3d.pt"


def test_a_constant_curve_against_the_expert_on_the_start_straight(tmp_path):
    """'Straight ahead, 28 m in 1.4 s' whatever the view: every row's predicted end is that point, and the
    expert's end on the straight is its speed × the horizon, straight ahead."""
    horizon, n = 1.4, 7
    cp = np.stack([np.arange(n + 1) * 20.0 * horizon / n, np.zeros(n + 1)], axis=1)
    md = default_metadata("bezier_no3d", hidden_size=16, horizon_s=horizon, extra={"output_scale": SCALE})
    ckpt = tmp_path / "straight.pt"
    save_checkpoint(ckpt, constant_model(md, cp))
    cfg = StretchConfig(checkpoint=ckpt, from_m=60.0, to_m=100.0, lead_in_m=40.0, out=tmp_path / "st", progress=False)
    report = evaluate_stretch(cfg)
    rows, s = report["rows"], report["summary"]
    assert s["frames"] == len(rows) > 20
    dist = np.array([r["lap_distance_m"] for r in rows])
    assert dist.min() >= 60.0 and dist.max() < 100.0 + 2.0 and np.all(np.diff(dist) > 0)
    for r in rows:
        assert r["predicted_end"] == pytest.approx([28.0, 0.0], abs=1e-3)
        assert r["expert_end"][0] == pytest.approx(r["speed_mps"] * horizon, rel=0.05)  # near its speed on a straight
        assert abs(r["expert_end"][1]) < 1.0
        assert r["fde_m"] == pytest.approx(float(np.hypot(*np.subtract(r["predicted_end"], r["expert_end"]))), abs=1e-4)
    assert s["fde_m"] == pytest.approx(np.mean([r["fde_m"] for r in rows]))
    assert s["worst_fde_m"] == max(r["fde_m"] for r in rows)
    assert json.loads((tmp_path / "st" / "report.json").read_text())["summary"] == s
    assert (tmp_path / "st" / "stretch.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert report["plots"] == ["stretch.png", "worst.png"]
    worst = cv2.imread(str(tmp_path / "st" / "worst.png"))
    h, w = md.image_height * VIEW_SCALE, md.image_width * VIEW_SCALE
    assert worst.shape == (2 * h, w, 3)  # the model's input, enlarged, over the view with the paths
    view = worst[h + 30 :].astype(int)  # below the legend
    for colour in (MODEL_BGR, EXPERT_BGR):  # both paths are drawn, straight ahead: near the middle column
        cols = np.nonzero((np.abs(view - colour).sum(-1) < 40).any(0))[0]
        assert len(cols) and abs(np.median(cols) - w / 2) < w / 10
    assert report["config"]["supersample"] == 1  # the checkpoint names no render: the plain one
    aa = evaluate_stretch(cfg.model_copy(update={"supersample": 2, "plots": False, "out": tmp_path / "aa"}))
    assert aa["config"]["supersample"] == 2 and aa["summary"]["frames"] == s["frames"]


def test_the_shipped_model_reads_its_own_hairpin(tmp_path):
    """Where the shipped model laps cleanly its predictions follow the expert through the hairpin: an
    error of ≈ 1.6 m (measured: 1.63 m over 900–1060 m); mirrored ego axes would make it tens of metres."""
    cfg = StretchConfig(checkpoint=SHIPPED, from_m=950.0, to_m=1010.0, plots=False, progress=False, out=tmp_path / "st")
    report = evaluate_stretch(cfg)
    s = report["summary"]
    print(f"hairpin: ADE {s['ade_m']:.2f} m, FDE {s['fde_m']:.2f} m over {s['frames']} frames")
    assert s["frames"] > 50
    assert s["ade_m"] < 2.5


@pytest.mark.parametrize(
    ("args", "needles"),
    [
        (("--from", "99999"), ("--from 99999", "the lap of")),
        (("--from", "500", "--to", "400"), ("--to 400", "not after --from 500")),
        (("--from", "-3"), ("--from", "not a number ≥ 0")),
    ],
)
def test_a_stretch_that_is_not_on_the_lap_is_named(tmp_path, args, needles):
    r = run_cli("evaluate-stretch", str(SHIPPED), *args, "--out", str(tmp_path / "o"), "--no-progress")
    assert_usage_error(r, *needles)
    assert not (tmp_path / "o").exists()


def test_an_end_to_end_model_is_refused_by_name(tmp_path):
    md = default_metadata("pilotnet", hidden_size=16)
    ckpt = tmp_path / "pilotnet.pt"
    save_checkpoint(ckpt, constant_model(md, np.array([0.1, 0.3])))
    r = run_cli("evaluate-stretch", str(ckpt), "--out", str(tmp_path / "o"), "--no-progress")
    assert_usage_error(r, "predicts controls", "compares paths")
