"""`deepracing evaluate-circuits`: real closed-loop processes per circuit, a summary, resuming, faults."""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

from hypothesis import given
from hypothesis import strategies as st

from evaluation.circuits import CircuitsConfig, _drive, circuit_dirs, circuit_row
from tests.launcher.cli_helpers import assert_usage_error, run_cli

SHIPPED = Path(__file__).resolve().parents[2] / "inference_server" / "checkpoints" / "bezier_no3d.pt"


@given(st.lists(st.text(min_size=0, max_size=12), min_size=1, max_size=8))
def test_circuit_dirs_are_unique_safe_names(names):
    dirs = circuit_dirs(names)
    assert len(dirs) == len(names)
    assert len(set(dirs)) == len(dirs)
    for d in dirs:
        assert d and d not in (".", "..")
        assert all(c.isascii() and (c.isalnum() or c in "-_.") for c in d), d


def test_the_same_track_name_twice_gets_a_suffix():
    assert circuit_dirs(["Spain", "Spain", "Spain-2", "a/b"]) == ["Spain", "Spain-2", "Spain-2-2", "a_b"]


def test_a_crash_row_says_where_and_how_much_of_the_lap():
    def run(crashed, laps, dist):
        return {"summary": {"crashed": crashed, "laps_completed": laps, "distance_m": dist}}

    report = {
        "summary": {
            "runs": 2, "successful_laps": 1, "crashes": 1, "distance_m": 750.0, "boundary_failures": 1.5,
            "bfs_m": 0.4, "mean_lap_time_s": 61.0,
        },
        "runs": [run(False, 1, 1000.0), run(True, 0, 500.0)],
        "config": {"speed_scale": 1.0},
    }  # fmt: skip
    row = circuit_row("procedural:7", "procedural-7", 1000.0, 1, report)
    assert row["runs_lapped"] == 1 and row["crash_at_m"] == [500.0]
    assert row["share_of_laps"] == 0.75


def test_two_circuits_side_by_side_then_resumed(tmp_path):
    out = tmp_path / "circ"
    ckpt = tmp_path / "model.pt"
    shutil.copy(SHIPPED, ckpt)
    args = ("evaluate-circuits", str(ckpt), "--tracks", "builtin", "procedural:3", "--max-seconds", "3")
    r = run_cli(*args, "--jobs", "2", "--out", str(out), "--no-progress", timeout=240)
    assert r.returncode == 0, r.stderr
    report = json.loads((out / "report.json").read_text())
    rows = report["circuits"]
    assert [x["name"] for x in rows] == ["deepracing-ring", "procedural-3"]
    for x in rows:
        own = json.loads((out / x["name"] / "report.json").read_text())  # evaluate-closedloop's own report
        assert own["config"]["track"] == x["track"] and own["config"]["max_seconds"] == 3.0
        assert x["status"] == "done" and not x["kept"]
        assert 0 < x["distance_m"] == own["summary"]["distance_m"]
        assert x["share_of_laps"] == x["distance_m"] / x["lap_length_m"]
    assert report["summary"]["evaluated"] == 2 and report["summary"]["failed"] == []
    assert "| procedural-3 |" in r.stdout and "out of time" in r.stdout
    assert (out / "circuits.png").stat().st_size > 5000
    assert (out / "report.md").read_text().startswith("| circuit |")

    stamp = (out / "procedural-3" / "report.json").stat().st_mtime_ns
    again = run_cli(*args, "--out", str(out), "--no-progress", timeout=120)
    assert again.returncode == 0, again.stderr
    assert all(x["kept"] for x in json.loads((out / "report.json").read_text())["circuits"])
    assert (out / "procedural-3" / "report.json").stat().st_mtime_ns == stamp

    longer = run_cli(*args[:-1], "4", "--tracks", "procedural:3", "--out", str(out), "--no-progress", timeout=120)
    assert longer.returncode == 0, longer.stderr
    (row,) = json.loads((out / "report.json").read_text())["circuits"]
    assert not row["kept"], "a report made with other settings must not stand for this run"

    expert = ("--pilot", "expert", "--tracks", "procedural:3", "--out", str(out), "--no-progress")
    ceiling = run_cli(*args[:-1], "4", *expert, timeout=120)
    assert ceiling.returncode == 0, ceiling.stderr
    report = json.loads((out / "report.json").read_text())
    (row,) = report["circuits"]
    assert not row["kept"], "the model's report must not stand for the expert pilot's"
    assert report["summary"]["pilot"] == "expert"
    assert json.loads((out / "procedural-3" / "report.json").read_text())["config"]["pilot"] == "expert"

    later = time.time() + 5
    os.utime(ckpt, (later, later))  # a retrained checkpoint at the same path
    retrained = run_cli(*args, "--tracks", "builtin", "--out", str(out), "--no-progress", timeout=120)
    assert retrained.returncode == 0, retrained.stderr
    (row,) = json.loads((out / "report.json").read_text())["circuits"]
    assert not row["kept"], "a report older than its checkpoint must not stand for it"


def test_a_circuit_that_fails_is_a_row_not_the_end(tmp_path):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    cfg = CircuitsConfig(checkpoint=junk, tracks=["builtin"], max_seconds=2, speed_scale=1.0, out=tmp_path / "o")
    row = _drive(cfg, "builtin", "deepracing-ring", 3926.0)
    assert row["status"] == "failed"
    assert "not a DeepRacing checkpoint" in row["error"]
    assert "Traceback" not in (tmp_path / "o" / "deepracing-ring" / "log.txt").read_text()


def test_bad_tracks_are_refused_before_anything_drives(tmp_path):
    out = tmp_path / "o"
    r = run_cli("evaluate-circuits", str(SHIPPED), "--tracks", "builtin", "procedural:x", "--out", str(out))
    assert_usage_error(r, "procedural:x")
    r = run_cli("evaluate-circuits", str(SHIPPED), "--tracks", "builtin", str(tmp_path / "Nowhere"), "--out", str(out))
    assert_usage_error(r, "Nowhere")
    r = run_cli("evaluate-circuits", str(SHIPPED), "--tracks", "builtin", "builtin", "--out", str(out))
    assert_usage_error(r, "--tracks names a circuit twice")
    assert not out.exists()


def test_a_file_that_is_not_a_checkpoint(tmp_path):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(bytes(range(256)))
    r = run_cli("evaluate-circuits", str(junk), "--out", str(tmp_path / "o"))
    assert_usage_error(r, f"{junk} is not a DeepRacing checkpoint")
    r = run_cli("evaluate-circuits", str(tmp_path / "nope.pt"), "--jobs", "0")
    assert_usage_error(r, "--jobs")
