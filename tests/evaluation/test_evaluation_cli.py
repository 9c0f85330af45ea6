"""`deepracing evaluate-*` with files that are not checkpoints and bad numbers: one line, exit 2."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.launcher.cli_helpers import assert_usage_error, run_cli


def test_random_bytes_are_not_a_checkpoint(tmp_path):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(bytes(range(256)) * 8)
    r = run_cli("evaluate-closedloop", str(junk), "--out", str(tmp_path / "out"), "--no-progress")
    assert_usage_error(r, f"{junk} is not a DeepRacing checkpoint")


def test_a_torch_file_that_is_not_a_checkpoint(tmp_path):
    import torch

    other = tmp_path / "weights.pt"
    torch.save({"conv.weight": torch.zeros(2, 2)}, other)
    r = run_cli("evaluate-closedloop", str(other), "--out", str(tmp_path / "out"), "--no-progress")
    assert_usage_error(r, f"{other} is not a DeepRacing checkpoint", "without metadata")


def test_a_missing_checkpoint(tmp_path):
    r = run_cli("evaluate-closedloop", str(tmp_path / "nope.pt"), "--out", str(tmp_path / "out"))
    assert_usage_error(r, "nope.pt", "does not exist")


@pytest.mark.parametrize(
    ("args", "needles"),
    [
        (("--laps", "0"), ("--laps", "positive integer")),
        (("--seed", "x"), ("--seed", "invalid int value")),
        (("--max-seconds", "-1"), ("--max-seconds", "positive number")),
        (("--gamma", "nan"), ("--gamma", "finite")),
        (("--max-lookahead", "0"), ("--max-lookahead", "positive number")),
        (("--speed-preview", "-0.1"), ("--speed-preview", "not a number ≥ 0")),
        (("--speed-reference", "apex"), ("--speed-reference", "invalid choice")),
        (("--pilot", "oracle"), ("--pilot", "invalid choice")),
        (("--expert-margin", "-1"), ("--expert-margin", "not a number ≥ 0")),
        (("--pursuit-origin", "-0.1"), ("--pursuit-origin", "not a number ≥ 0")),
        (("--steering", "arc"), ("--steering", "invalid choice")),
        (("--curvature-preview", "-1"), ("--curvature-preview", "not a number ≥ 0")),
    ],
)
def test_bad_numbers_name_the_flag(tmp_path, args, needles):
    assert_usage_error(run_cli("evaluate-closedloop", str(tmp_path / "m.pt"), *args), *needles)


def test_a_lookahead_range_that_is_empty(tmp_path):
    shipped = Path(__file__).resolve().parents[2] / "inference_server" / "checkpoints" / "bezier_no3d.pt"
    r = run_cli("evaluate-closedloop", str(shipped), "--max-lookahead", "4", "--out", str(tmp_path / "o"))
    assert_usage_error(r, "--max-lookahead 4.0", "--min-lookahead 6.0")
    assert not (tmp_path / "o").exists()


def test_the_lookahead_range_reaches_the_controller():
    from evaluation.closedloop import ClosedLoopConfig, TrajectoryPilot
    from inference_server.models.base import ModelMetadata
    from simulator.vehicle import VehicleConfig

    cfg = ClosedLoopConfig(checkpoint=Path("unused.pt"), min_lookahead_m=8.0, max_lookahead_m=30.0)
    p = TrajectoryPilot(ModelMetadata(architecture="bezier", output="bezier"), VehicleConfig(), cfg).params
    assert (p.min_lookahead_m, p.max_lookahead_m) == (8.0, 30.0)


def test_the_pursuit_origin_reaches_the_controller():
    from evaluation.closedloop import ClosedLoopConfig, TrajectoryPilot
    from inference_server.models.base import ModelMetadata
    from simulator.vehicle import VehicleConfig

    md = ModelMetadata(architecture="bezier", output="bezier")
    default = TrajectoryPilot(md, VehicleConfig(), ClosedLoopConfig(checkpoint=Path("unused.pt"))).params
    assert default.pursuit_origin_s == 0.0
    cfg = ClosedLoopConfig(checkpoint=Path("unused.pt"), pursuit_origin_s=0.1)
    assert TrajectoryPilot(md, VehicleConfig(), cfg).params.pursuit_origin_s == 0.1
    assert (default.steering, default.curvature_preview_s) == ("pursuit", 0.15)
    cfg = ClosedLoopConfig(checkpoint=Path("unused.pt"), steering="curvature", curvature_preview_s=0.2)
    p = TrajectoryPilot(md, VehicleConfig(), cfg).params
    assert (p.steering, p.curvature_preview_s) == ("curvature", 0.2)


def test_the_speed_reference_reaches_the_controller():
    from evaluation.closedloop import ClosedLoopConfig, TrajectoryPilot
    from inference_server.models.base import ModelMetadata
    from simulator.vehicle import VehicleConfig

    md = ModelMetadata(architecture="bezier", output="bezier")
    default = TrajectoryPilot(md, VehicleConfig(), ClosedLoopConfig(checkpoint=Path("unused.pt"))).params
    assert (default.speed_reference, default.speed_preview_s) == ("preview", 0.1)
    cfg = ClosedLoopConfig(checkpoint=Path("unused.pt"), speed_reference="lookahead", speed_preview_s=0.3)
    p = TrajectoryPilot(md, VehicleConfig(), cfg).params
    assert (p.speed_reference, p.speed_preview_s) == ("lookahead", 0.3)


def test_openloop_random_bytes_checkpoint_against_a_missing_dataset(tmp_path):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"\0" * 10)
    assert_usage_error(run_cli("evaluate-openloop", str(junk), "--data", str(tmp_path / "ds")), "ds")
