"""Open-loop report on a generated dataset; a short lockstep closed-loop run of a model."""

from __future__ import annotations

import json

import pytest

from evaluation.closedloop import ClosedLoopConfig, evaluate_closedloop
from evaluation.openloop import evaluate_openloop
from inference_server.models.base import save_checkpoint
from inference_server.models.registry import build_model, default_metadata
from protocol.errors import UsageError
from training.dataset import synthetic_dataset


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval")
    ds = synthetic_dataset(root / "ds", num_recordings=2, frames_per_recording=20)
    out = []
    for name in ("pilotnet", "waypoint_no3d", "bezier_no3d"):
        md = default_metadata(name, hidden_size=16, extra={"output_scale": 10.0} if name != "pilotnet" else {})
        path = root / f"{name}.pt"
        save_checkpoint(path, build_model(md).eval())
        out.append(path)
    return root, ds, out


def test_openloop_report(checkpoints):
    root, ds, ckpts = checkpoints
    report = evaluate_openloop(ckpts, ds, root / "report", progress=False)
    rows = {r["model"]: r for r in report["rows"]}
    assert rows["pilotnet"]["steer_rmse"] > 0 and rows["pilotnet"]["throttle_rmse"] > 0
    for name in ("waypoint_no3d", "bezier_no3d"):
        assert rows[name]["ade_m"] > 0 and rows[name]["fde_m"] >= 0 and rows[name]["vel_mps"] > 0
    assert json.loads((root / "report" / "report.json").read_text())["split"] == "val"
    md = (root / "report" / "report.md").read_text()
    assert "| pilotnet |" in md and "0.179 / 0.317" in md
    assert (root / "report" / "paths.png").stat().st_size > 0 and (root / "report" / "errors.png").stat().st_size > 0


def test_openloop_errors(checkpoints, tmp_path):
    _root, ds, ckpts = checkpoints
    with pytest.raises(UsageError, match="does not exist"):
        evaluate_openloop([tmp_path / "none.pt"], ds, tmp_path / "r", progress=False)
    with pytest.raises(UsageError, match="does not exist"):
        evaluate_openloop(ckpts[:1], tmp_path / "nods", tmp_path / "r", progress=False)


def test_closedloop_short_run(checkpoints, tmp_path):
    _, _, ckpts = checkpoints
    cfg = ClosedLoopConfig(checkpoint=ckpts[2], max_seconds=3.0, out=tmp_path / "cl", progress=False)
    report = evaluate_closedloop(cfg)
    s = report["summary"]
    assert s["model"] == "bezier_no3d" and s["distance_m"] >= 0
    assert report["runs"][0]["summary"]["sim_time_s"] > 0
    assert (tmp_path / "cl" / "report.json").is_file() and (tmp_path / "cl" / "closedloop.png").is_file()
