"""The second shipped checkpoint, for circuits the model has not seen: it carries its controller (curvature
steering, speed scale 0.9), stays out of the default's way, and drives an unseen generated circuit cleanly."""

from __future__ import annotations

from pathlib import Path

import pytest

from evaluation.closedloop import ClosedLoopConfig, evaluate_closedloop
from inference_server.config import default_checkpoint
from inference_server.models.base import read_metadata

CHECKPOINTS = Path(__file__).resolve().parents[2] / "inference_server" / "checkpoints"
GENERAL = CHECKPOINTS / "bezier_no3d_general.pt"
pytestmark = pytest.mark.skipif(not GENERAL.is_file(), reason="no general checkpoint shipped")


def test_it_names_its_controller_and_recipe_and_is_not_the_default():
    md = read_metadata(GENERAL)
    assert (md.model_id, md.steering, md.speed_scale) == ("admiralnet-bezier-no3d-general", "curvature", 0.9)
    assert "--corner-weight 4" in md.training["command"] and "c2_Britain" in md.training["data"]
    assert default_checkpoint() == CHECKPOINTS / "bezier_no3d.pt"  # the one that meets the built-in lap's targets


def test_it_drives_a_circuit_it_never_saw_through_its_own_controller(tmp_path):
    """procedural:2002 is in no training set. Without a flag the run takes the checkpoint's steering law and
    speed scale; its first ≈ 1,280 m (25 s) stay inside the limits (its whole lap: 50.2 s, no failure)."""
    cfg = ClosedLoopConfig(
        checkpoint=GENERAL, track="procedural:2002", max_seconds=25.0, out=tmp_path / "cl", progress=False
    )
    report = evaluate_closedloop(cfg)
    s, c = report["summary"], report["config"]
    print(f"general checkpoint on procedural:2002, 25 s: {s['distance_m']:.0f} m, {s['boundary_failures']} failures")
    assert (c["steering"], c["speed_scale"]) == ("curvature", 0.9)
    assert s["crashes"] == 0 and s["boundary_failures"] == 0
    assert s["distance_m"] > 1100.0
