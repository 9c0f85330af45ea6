"""`deepracing controller` user mistakes (bad endpoints, a taken listen port, bad numbers → one line, exit 2)
and the speed-reference flags."""

from __future__ import annotations

import json
import socket

from tests.launcher.cli_helpers import assert_usage_error, run_cli


def test_bad_connect_endpoint():
    assert_usage_error(run_cli("controller", "--connect", "foo:bar"), "--connect", "'foo:bar'", "PROTOCOL/ADDRESS")


def test_endpoint_without_a_port():
    assert_usage_error(run_cli("controller", "--listen", "tcp/127.0.0.1"), "--listen", "HOST:PORT")


def test_listen_port_in_use():
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        r = run_cli("controller", "--listen", f"tcp/127.0.0.1:{port}", "--duration", "1")
    assert_usage_error(r, "--listen", f"port {port}", "already in use")


def test_bad_numbers():
    assert_usage_error(run_cli("controller", "--samples", "0"), "--samples", "positive integer")
    assert_usage_error(run_cli("controller", "--duration", "-3"), "--duration", "positive number")
    assert_usage_error(run_cli("controller", "--gamma", "-1", "--print-config"), "gamma", "greater than 0")
    assert_usage_error(
        run_cli("controller", "--speed-preview", "5", "--print-config"), "speed_preview_s", "less than or equal to 2"
    )
    assert_usage_error(
        run_cli("controller", "--pursuit-origin", "0.8", "--print-config"),
        "pursuit_origin_s",
        "less than or equal to 0.5",
    )


def test_the_pursuit_origin_reaches_the_settings():
    assert json.loads(run_cli("controller", "--print-config").stdout)["pursuit_origin_s"] == 0.0  # the paper's
    r = run_cli("controller", "--pursuit-origin", "0.1", "--print-config")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["pursuit_origin_s"] == 0.1


def test_the_steering_flags_reach_the_settings():
    defaults = json.loads(run_cli("controller", "--print-config").stdout)
    assert (defaults["steering"], defaults["curvature_preview_s"]) == (None, 0.15)  # the checkpoint's, else pursuit
    r = run_cli("controller", "--steering", "curvature", "--curvature-preview", "0.2", "--print-config")
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout)
    assert (got["steering"], got["curvature_preview_s"]) == ("curvature", 0.2)
    assert_usage_error(run_cli("controller", "--steering", "arc", "--print-config"), "--steering", "invalid choice")
    assert_usage_error(
        run_cli("controller", "--curvature-preview", "3", "--print-config"),
        "curvature_preview_s",
        "less than or equal to 1",
    )


def test_the_speed_reference_flags_reach_the_settings():
    r = run_cli("controller", "--speed-reference", "lookahead", "--speed-preview", "0.25", "--print-config")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert (s["speed_reference"], s["speed_preview_s"]) == ("lookahead", 0.25)
    default = json.loads(run_cli("controller", "--print-config").stdout)
    assert (default["speed_reference"], default["speed_preview_s"]) == ("preview", 0.1)
    assert default["speed_scale"] is None  # the checkpoint's calibration, from each prediction
    assert json.loads(run_cli("controller", "--speed-scale", "1.1", "--print-config").stdout)["speed_scale"] == 1.1
    # the start line says which speed the law follows (a real controller, one second, no server: safe commands)
    for flags, words in ((("--speed-preview", "0.2"), "on the speed 0.2 s ahead × the model's speed scale"),
                         (("--speed-reference", "lookahead"), "on the speed at the lookahead point")):  # fmt: skip
        r = run_cli("controller", "--duration", "1", *flags)
        assert r.returncode == 0, r.stderr
        assert words in r.stdout.splitlines()[0], r.stdout
