"""The learning CLI end to end in subprocesses: collect → label → train → evaluate-openloop → export."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def run(*args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "launcher.main", *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout
    )


def test_pipeline_smoke(tmp_path):
    rec, ds, tr, ev, ex = (tmp_path / n for n in ("rec", "ds", "train", "eval", "export"))
    r = run("collect", "--out", str(rec), "--sessions", "2", "--seconds", "4", "--perturb-every", "0", "--no-progress")
    assert r.returncode == 0, r.stderr
    assert len(json.loads(r.stdout)["sessions"]) == 2
    r = run("label", str(rec), "--out", str(ds), "--no-progress")
    assert r.returncode == 0, r.stderr
    manifest = json.loads((ds / "manifest.json").read_text())
    assert manifest["format_version"] == 1 and manifest["split"]["val_recordings"] == [1]
    r = run("train", "bezier_no3d", "--data", str(ds), "--out", str(tr), "--epochs", "1", "--train-limit", "16",
            "--batch-size", "8", "--no-progress")  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert (tr / "best.pt").is_file() and (tr / "last.pt").is_file() and (tr / "log.csv").is_file()
    from inference_server.models.base import read_metadata

    recipe = read_metadata(tr / "best.pt").training  # the checkpoint names its data and the command that made it
    assert recipe["command"] == (
        f"deepracing train bezier_no3d --data {ds} --out {tr} --epochs 1 --train-limit 16 --batch-size 8 --no-progress"
    )
    assert recipe["data"] == str(ds) and recipe["tracks"] == "builtin" and recipe["looks"] == "plain"
    r = run("evaluate-openloop", str(tr / "best.pt"), "--data", str(ds), "--out", str(ev), "--limit", "32",
            "--no-progress")  # fmt: skip
    assert r.returncode == 0, r.stderr
    report = json.loads((ev / "report.json").read_text())
    assert report["rows"][0]["model"] == "bezier_no3d" and report["rows"][0]["ade_m"] > 0
    assert (ev / "paths.png").is_file() and (ev / "report.md").is_file()
    assert read_metadata(tr / "best.pt").speed_scale == 1.0  # trained: uncalibrated
    r = run("export", str(tr / "best.pt"), "--out", str(ex), "--format", "onnx", "torchscript", "--half",
            "--speed-scale", "1.06", "--steering", "curvature", "--model-id", "ring-general",
            "--supersample", "3")  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert (ex / "best.onnx").is_file() and (ex / "best.ts").is_file() and (ex / "best.half.pt").is_file()
    onnx_meta = json.loads((ex / "best.onnx.json").read_text())
    assert onnx_meta["architecture"] == "bezier" and onnx_meta["speed_scale"] == 1.06
    assert read_metadata(ex / "best.half.pt").speed_scale == json.loads(r.stdout)["speed_scale"] == 1.06
    assert onnx_meta["steering"] == read_metadata(ex / "best.half.pt").steering == "curvature"
    assert json.loads(r.stdout)["steering"] == "curvature"
    assert onnx_meta["model_id"] == read_metadata(ex / "best.half.pt").model_id == "ring-general"
    assert json.loads(r.stdout)["model_id"] == "ring-general"
    # the render it was trained on, where evaluate-closedloop and dagger read it
    assert (
        onnx_meta["extra"]["camera_supersample"] == read_metadata(ex / "best.half.pt").extra["camera_supersample"] == 3
    )
    assert json.loads(r.stdout)["supersample"] == 3


@pytest.mark.parametrize(
    "args, message",
    [
        (("train", "bezier", "--data", "/nonexistent/ds"), "does not exist"),
        (("label", "/nonexistent/x.mcap", "--out", "/tmp/never"), "does not exist"),
        (("evaluate-openloop", "/nonexistent/m.pt", "--data", "/nonexistent"), "does not exist"),
        (("export", "/nonexistent/m.pt"), "does not exist"),
        (("export", "pyproject.toml", "--speed-scale", "3"), "--speed-scale 3: need 0 < K ≤ 2"),
        (("export", "pyproject.toml", "--model-id", "a b"), "--model-id 'a b': use letters, digits"),
        (("collect", "--size", "200by66"), "WIDTHxHEIGHT"),
        (("collect", "--supersample", "8"), "argument --supersample: 8 is not an integer from 1 to 4"),
    ],
)
def test_clear_errors(args, message):
    r = run(*args, timeout=60)
    assert r.returncode == 2
    assert message in r.stderr
    assert "Traceback" not in r.stderr


def test_files_that_are_not_what_they_claim_are_one_line(tmp_path):
    import torch

    from tests.launcher.cli_helpers import assert_usage_error, run_cli

    junk = tmp_path / "junk.pt"
    junk.write_bytes(bytes(range(256)) * 4)
    other = tmp_path / "other.pt"
    torch.save([1, 2, 3], other)
    assert_usage_error(run_cli("export", str(junk)), f"{junk} is not a DeepRacing checkpoint")
    assert_usage_error(run_cli("dagger", str(other), "--out", str(tmp_path / "d")), f"{other} is not a DeepRacing")
    rec = tmp_path / "junk.mcap"
    rec.write_bytes(b"not an mcap at all")
    # checked before the progress bar starts, so the error is the only line
    assert_usage_error(run_cli("label", str(rec), "--out", str(tmp_path / "ds")), f"{rec} is not an MCAP file")


@pytest.mark.parametrize(
    ("args", "needles"),
    [
        (("collect", "--size", "0x0"), ("--size", "positive")),
        (("collect", "--sessions", "0"), ("--sessions", "positive integer")),
        (("train", "bezier", "--data", "/nonexistent", "--epochs", "0"), ("--epochs", "positive integer")),
        (("train", "bezier", "--data", "/nonexistent", "--lr", "fast"), ("--lr", "'fast' is not a number")),
        (("label", "x.mcap", "--out", "ds", "--val-fraction", "2"), ("--val-fraction", "[0, 1]")),
    ],
)
def test_bad_numbers_and_sizes_name_the_flag(args, needles):
    from tests.launcher.cli_helpers import assert_usage_error, run_cli

    assert_usage_error(run_cli(*args), *needles)
