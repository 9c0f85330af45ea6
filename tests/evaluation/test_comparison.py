"""The comparison table from a comparison run's files (written here as the pipeline writes them)."""

from __future__ import annotations

import json

import cv2

from evaluation.comparison import PAPER_CLOSED_LOOP, collect, markdown
from tests.launcher.cli_helpers import assert_usage_error, run_cli

LOG_HEAD = "epoch,step,lr,train_loss,val_loss,ade,fde,steer_rmse,throttle_rmse,samples_per_s,elapsed_s\n"


def _fake_run(root, cfg: str, steps: int, batch: int, val: float, summary: dict | None, ol: dict | None) -> None:
    run = root / cfg
    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"batch_size": batch}))
    (run / "log.csv").write_text(
        LOG_HEAD + f"0,{steps // 2},0.001,9,9.5,,,,,20,100\n1,{steps},0.001,8,{val},,,,,20,200\n"
    )
    if ol is not None:
        (root / f"ol_{cfg}").mkdir()
        (root / f"ol_{cfg}" / "report.json").write_text(json.dumps({"rows": [ol]}))
    if summary is not None:
        (root / f"cl_{cfg}").mkdir()
        (root / f"cl_{cfg}" / "report.json").write_text(json.dumps({"summary": summary, "runs": []}))


SUMMARY = {"runs": 5, "successful_laps": 3, "crashes": 2, "mean_lap_time_s": 84.5, "boundary_failures": 2.4,
           "bfs_m": 0.512, "tbf_s": 20.25, "dbf_m": 900.4, "distance_m": 3100.0, "model_ms_p50": 12.34}  # fmt: skip


def test_rows_hold_each_step_and_the_paper_beside_ours(tmp_path):
    _fake_run(tmp_path, "bezier", 1250, 32, 5.25, SUMMARY, {"ade_m": 4.5, "fde_m": 9.0})
    _fake_run(tmp_path, "pilotnet", 100, 16, 0.5, None, {"steer_rmse": 0.2, "throttle_rmse": 0.3})
    with (tmp_path / "bezier" / "log.csv").open("a") as log:  # resumed after an interruption: elapsed restarts
        log.write("2,1250,0.001,8,5.25,,,,,20,150\n")
    got = {r.config: r for r in collect(tmp_path)}
    assert got["bezier"].samples_seen == 1250 * 32 and got["pilotnet"].samples_seen == 100 * 16
    assert got["bezier"].train_s == 200.0 + 150.0 and got["pilotnet"].train_s == 200.0  # parts summed
    assert [got[c].status for c in ("bezier", "pilotnet", "cnn_lstm")] == ["done", "driving", "pending"]
    table = markdown(list(got.values())).splitlines()
    row = next(ln for ln in table if ln.startswith("| bezier |"))
    cells = [c.strip() for c in row.strip("|").split(" | ")]
    paper = PAPER_CLOSED_LOOP["bezier"]
    assert cells[1] == "3/5 \\| 5/5"
    assert (
        cells[2] == "84.50 \\| 101.72" and cells[3] == "2.4 \\| 1.8" and cells[4] == f"0.512 \\| {paper['bfs_m']:.3f}"
    )
    assert cells[5:9] == ["20.2 \\| 33.6", "900 \\| 1786", "3100", "2"]
    cost = next(ln for ln in table if ln.startswith("| bezier |") and "40,000" in ln)
    assert "| 5.8 |" in cost and "| 4.50 |" in cost and "| 12.3 |" in cost
    e2e = next(ln for ln in table if ln.startswith("| pilotnet |") and "0.179 / 0.317" in ln)
    assert "| 0.200 |" in e2e and "| 0.300 |" in e2e
    assert any(ln.startswith("| pilotnet | *driving*") for ln in table)


def test_dnf_and_our_own_configuration(tmp_path):
    dnf = SUMMARY | {"successful_laps": 0, "mean_lap_time_s": None}
    _fake_run(tmp_path, "cnn_lstm", 10, 32, 1.0, dnf, {})
    _fake_run(tmp_path, "bezier_stream3d", 10, 32, 1.0, SUMMARY, {})
    table = markdown(collect(tmp_path))
    assert "| cnn_lstm | 0/5 \\| 0/5 | DNF \\| DNF |" in table
    assert "| bezier_stream3d | 3/5 | 84.50 | 2.4 | 0.512 |" in table  # not in the paper: ours alone


def test_cli_writes_table_json_and_plots(tmp_path):
    runs = tmp_path / "runs"
    _fake_run(runs, "bezier", 1250, 32, 5.25, SUMMARY, {"ade_m": 4.5, "fde_m": 9.0})
    _fake_run(runs, "pilotnet", 100, 16, 0.5, SUMMARY | {"distance_m": 400.0}, {"steer_rmse": 0.2})
    out = tmp_path / "docs"
    res = run_cli("evaluate-compare", str(runs), "--out", str(out), timeout=120)
    assert res.returncode == 0, res.stderr
    assert "2 of 7 configurations evaluated" in res.stdout
    report = json.loads((out / "comparison.json").read_text())
    assert [r["status"] for r in report["results"]].count("done") == 2
    assert report["plots"] == ["distance.png", "openloop_vs_closedloop.png"]
    for name in report["plots"]:
        img = cv2.imread(str(out / name))
        assert img is not None and img.shape[0] > 200 and img.std() > 5  # a drawn figure, not a blank canvas
    assert (out / "comparison.md").read_text().count("![") == 2


def test_missing_run_directory_is_one_line(tmp_path):
    assert_usage_error(run_cli("evaluate-compare", str(tmp_path / "nope"), "--out", str(tmp_path / "o")), "nope")
