"""Agent settings: defaults < config file < DEEPRACING_AGENT_* environment < command-line flags."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from capture_agent import cli
from protocol.errors import UsageError


def _parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers()
    cli.register(sub)
    return parser.parse_args(["agent", *argv])


def test_defaults_run_the_demo(monkeypatch) -> None:
    for k in list(__import__("os").environ):
        if k.startswith("DEEPRACING_AGENT_"):
            monkeypatch.delenv(k)
    s = cli.settings_from_args(_parse([]))
    assert s.frame_source == "sim:default" and s.udp_port == 20777 and s.size == (200, 66)
    assert s.joystick == "none" and s.deadman.timeout_ms == 200 and s.zenoh.mode == "peer"
    assert s.encoding == "raw" and s.record is None


def test_layers_file_then_env_then_flags(tmp_path: Path, monkeypatch) -> None:
    cfg = tmp_path / "agent.toml"
    cfg.write_text(
        'car = "file"\nudp_port = 1111\nframe_size = "160x48"\nencoding = "jpeg"\n'
        "[deadman]\ntimeout_ms = 300\nsafe_brake = 0.9\n"
        '[zenoh]\nmode = "client"\nconnect = ["tcp/10.0.0.1:7447"]\n'
    )
    monkeypatch.setenv("DEEPRACING_AGENT_UDP_PORT", "2222")
    monkeypatch.setenv("DEEPRACING_AGENT_DEADMAN__TIMEOUT_MS", "250")
    s = cli.settings_from_args(_parse(["--config", str(cfg), "--car", "flag", "--safe-brake", "0.3"]))
    assert s.car == "flag"  # flag over file
    assert s.udp_port == 2222  # env over file
    assert s.frame_size == "160x48" and s.encoding == "jpeg"  # file over defaults
    assert s.deadman.timeout_ms == 250 and s.deadman.safe_brake == 0.3  # env and flag merged into the file's table
    assert s.zenoh.mode == "client" and s.zenoh.connect == ["tcp/10.0.0.1:7447"]
    s2 = cli.settings_from_args(_parse(["--config", str(cfg), "--connect", "tcp/127.0.0.1:9", "--raw", "--no-udp"]))
    assert s2.zenoh.connect == ["tcp/127.0.0.1:9"] and s2.zenoh.mode == "client"
    assert s2.encoding == "raw" and s2.udp_port is None


def test_json_config_and_agent_table(tmp_path: Path) -> None:
    j = tmp_path / "a.json"
    j.write_text('{"car": "j1", "rate_hz": 30}')
    assert cli.settings_from_args(_parse(["--config", str(j)])).rate_hz == 30
    t = tmp_path / "all.toml"
    t.write_text('[agent]\ncar = "t1"\n[server]\nport = 1\n')
    assert cli.settings_from_args(_parse(["--config", str(t)])).car == "t1"


@pytest.mark.parametrize(
    ("text", "match"),
    [("udp_port = 99999\n", "udp_port"), ("nonsense = 1\n", "nonsense"), ("car = [\n", "not valid TOML")],
)
def test_bad_config_is_a_usage_error(tmp_path: Path, text: str, match: str) -> None:
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(UsageError, match=match):
        cli.settings_from_args(_parse(["--config", str(p)]))


def test_bad_env_is_a_usage_error(monkeypatch) -> None:
    monkeypatch.setenv("DEEPRACING_AGENT_ROI", "1,2,3")
    with pytest.raises(UsageError, match="roi"):
        cli.settings_from_args(_parse([]))
