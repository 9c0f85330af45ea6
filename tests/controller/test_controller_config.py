"""Controller settings: defaults < file (TOML/JSON) < environment < flags, with clear errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from controller.config import ControllerSettings, load_settings
from protocol.errors import UsageError

CLI = Path(sys.executable).parent / "deepracing"


def test_defaults_run_the_demo_car():
    s = ControllerSettings()
    assert (s.car, s.wheelbase_m, s.max_steer_rad, s.stale_after_ms, s.speed_law) == ("0", 3.6, 0.35, 100.0, "bangbang")
    assert s.tick_hz >= 60
    assert s.zenoh.multicast_scouting is False


def test_precedence_defaults_file_env_flags(tmp_path, monkeypatch):
    cfg = tmp_path / "c.toml"
    cfg.write_text('[controller]\ngamma = 0.7\nwheelbase_m = 3.0\ncar = "file"\nspeed_law = "pi"\n')
    s = load_settings(cfg)
    assert (s.gamma, s.wheelbase_m, s.car, s.speed_law) == (0.7, 3.0, "file", "pi")
    monkeypatch.setenv("DEEPRACING_CONTROLLER_GAMMA", "0.9")
    monkeypatch.setenv("DEEPRACING_CONTROLLER_ZENOH__CONNECT", '["tcp/127.0.0.1:9"]')
    s = load_settings(cfg)
    assert (s.gamma, s.wheelbase_m) == (0.9, 3.0)
    assert s.zenoh.connect == ["tcp/127.0.0.1:9"]
    s = load_settings(cfg, gamma=1.1, car=None)
    assert (s.gamma, s.car) == (1.1, "file")


def test_json_file_without_section(tmp_path):
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"stale_after_ms": 50, "zenoh": {"mode": "client", "connect": ["tcp/10.0.0.2:7447"]}}))
    s = load_settings(cfg)
    assert s.stale_after_ms == 50 and s.zenoh.mode == "client"


@pytest.mark.parametrize(
    ("text", "suffix", "match"),
    [
        ("gamma = [", ".toml", "not valid TOML"),
        ("{", ".json", "not valid JSON"),
        ("gamma = -1", ".toml", "gamma"),
        ("bogus = 1", ".toml", "bogus"),
        ('car = "a/b"', ".toml", "car"),
        ("min_lookahead_m = 10\nmax_lookahead_m = 5", ".toml", "max_lookahead_m"),
    ],
)
def test_bad_config_is_a_usage_error(tmp_path, text, suffix, match):
    cfg = tmp_path / f"c{suffix}"
    cfg.write_text(text)
    with pytest.raises(UsageError, match=match):
        load_settings(cfg)


def test_missing_file_is_a_usage_error(tmp_path):
    with pytest.raises(UsageError, match="does not exist"):
        load_settings(tmp_path / "nope.toml")


def test_cli_flags_beat_env_and_file_and_errors_are_one_line(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text("gamma = 0.7\nstale_after_ms = 80\n")
    env = {"DEEPRACING_CONTROLLER_STALE_AFTER_MS": "90", "PATH": "/usr/bin:/bin"}
    out = subprocess.run(
        [
            str(CLI),
            "controller",
            "--config",
            str(cfg),
            "--gamma",
            "0.6",
            "--connect",
            "tcp/127.0.0.1:1",
            "--print-config",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=60,
        check=True,
    )
    s = json.loads(out.stdout)
    assert (s["gamma"], s["stale_after_ms"], s["zenoh"]["connect"]) == (0.6, 90.0, ["tcp/127.0.0.1:1"])
    bad = subprocess.run(
        [str(CLI), "controller", "--stale-ms", "0", "--print-config"], capture_output=True, text=True, timeout=60
    )
    assert bad.returncode == 2
    assert "stale_after_ms" in bad.stderr and "Traceback" not in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1
