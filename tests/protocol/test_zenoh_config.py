import json

import pytest
import zenoh
from pydantic import ValidationError

from protocol.zenoh_config import ZenohSettings


def test_settings_produce_a_config_zenoh_accepts():
    s = ZenohSettings(mode="client", connect=["tcp/127.0.0.1:7447"])
    cfg = json.loads(s.to_json5())
    assert cfg["scouting"]["multicast"]["enabled"] is False
    zenoh.Config.from_json5(s.to_json5())


def test_bad_endpoint_is_named():
    with pytest.raises(ValidationError, match=r"127\.0\.0\.1:7447"):
        ZenohSettings(connect=["127.0.0.1:7447"])


@pytest.mark.parametrize(
    "ep",
    [
        "tcp/127.0.0.1:7447",
        "tcp/0.0.0.0:0",
        "tcp/[::1]:7447",
        "tcp/localhost:7447",
        "tls/server.lan:7448",
        "udp/10.0.0.2:7447",
        "quic/host:7447",
        "ws/127.0.0.1:8000",
        "tcp/127.0.0.1:7447#iface=eth0",
        "tcp/127.0.0.1:7447?prio=1-7",
        "unixsock-stream//tmp/zenoh.sock",
    ],
)
def test_valid_endpoints_pass_and_zenoh_accepts_them(ep):
    from protocol.zenoh_config import ZenohTls

    tls = ZenohTls(cert="host.pem", key="host.key") if ep.startswith("tls/") else None
    s = ZenohSettings(listen=[ep], tls=tls)
    zenoh.Config.from_json5(s.to_json5())


@pytest.mark.parametrize(
    ("ep", "why"),
    [
        ("foo:bar", "PROTOCOL/ADDRESS"),
        ("tcp/127.0.0.1", "HOST:PORT"),
        ("tcp/127.0.0.1:99999", "0–65535"),
        ("tcp/:7447", "HOST:PORT"),
        ("tcp/host:port", "HOST:PORT"),
        ("http/127.0.0.1:80", "PROTOCOL"),
        ("tcp/", "no address"),
    ],
)
def test_bad_endpoints_say_why(ep, why):
    from protocol.zenoh_config import split_endpoint

    with pytest.raises(ValueError, match=why):
        split_endpoint(ep)


def test_a_peer_that_only_connects_runs_as_a_client_that_waits_for_its_hub():
    from protocol.zenoh_config import HUB_WAIT_MS

    only = json.loads(ZenohSettings(connect=["tcp/127.0.0.1:7447"]).to_json5())
    assert only["mode"] == "client" and only["connect"]["timeout_ms"] == HUB_WAIT_MS
    assert only["listen"] == {"endpoints": []}
    both = json.loads(ZenohSettings(connect=["tcp/127.0.0.1:7447"], listen=["tcp/127.0.0.1:0"]).to_json5())
    assert both["mode"] == "peer" and both["connect"]["timeout_ms"] == 2000
    alone = json.loads(ZenohSettings().to_json5())
    assert alone["mode"] == "peer" and alone["listen"] == {"endpoints": []}


def test_tls_settings_reach_the_config_and_incomplete_ones_are_named():
    from protocol.zenoh_config import ZenohTls

    s = ZenohSettings(listen=["tls/127.0.0.1:7448"], tls=ZenohTls(ca="ca.pem", cert="h.pem", key="h.key", mtls=True))
    tls = json.loads(s.to_json5())["transport"]["link"]["tls"]
    assert tls["enable_mtls"] and tls["root_ca_certificate"] == "ca.pem" and tls["connect_private_key"] == "h.key"
    zenoh.Config.from_json5(s.to_json5())
    with pytest.raises(ValidationError, match=r"tls\.cert and tls\.key"):
        ZenohTls(cert="h.pem")
    with pytest.raises(ValidationError, match="mutual TLS needs"):
        ZenohTls(cert="h.pem", key="h.key", mtls=True)
    with pytest.raises(ValidationError, match="tls/ listen endpoint needs"):
        ZenohSettings(listen=["tls/127.0.0.1:7448"], tls=ZenohTls(ca="ca.pem"))


def test_a_dead_link_is_closed_after_the_lease_and_reconnects_quickly():
    """A cut link outliving the lease is closed and redialled within RETRY_MAX_MS once the route is back
    (with Zenoh's 10 s lease a 3 s cut waited on TCP's backoff: driving resumed 1.6 s after the link)."""
    from protocol.zenoh_config import LEASE_MS, RETRY_MAX_MS

    cfg = json.loads(ZenohSettings(connect=["tcp/127.0.0.1:7447"]).to_json5())
    assert cfg["transport"]["link"]["tx"] == {"lease": LEASE_MS, "keep_alive": 4}
    assert cfg["connect"]["retry"]["period_max_ms"] == RETRY_MAX_MS < LEASE_MS
    parsed = zenoh.Config.from_json5(json.dumps(cfg))
    assert json.loads(parsed.get_json("transport/link/tx/lease")) == LEASE_MS
    own = json.loads(ZenohSettings(lease_ms=5000).to_json5())["transport"]["link"]["tx"]["lease"]
    assert own == 5000
    with pytest.raises(ValidationError):
        ZenohSettings(lease_ms=50)


@pytest.mark.parametrize(
    "argv",
    [
        ["agent", "--frame-source", "none", "--no-udp", "--seconds", "1"],
        ["controller"],
        ["replay", "REC"],
        ["router", "--listen", "tls/127.0.0.1:0", "--zenoh-mtls"],
        ["server", "--http-port", "0"],
    ],
    ids=lambda a: a[0],
)
def test_a_missing_tls_file_is_one_line_before_any_connect_timeout(tmp_path, argv):
    """Zenoh itself waits out its connect timeout and reports a timeout; each role names the file at once."""
    from launcher.certs import ensure_ca, issue
    from tests.launcher.cli_helpers import assert_usage_error, run_cli

    pki = tmp_path / "pki"
    ensure_ca(pki)
    issue(pki, "host")
    rec = tmp_path / "r.mcap"
    if "REC" in argv:
        from protocol.recording import RecordingWriter

        RecordingWriter(rec, car_id="0").close()
    argv = [str(rec) if a == "REC" else a for a in argv]
    gone = tmp_path / "nowhere" / "ca.pem"
    tls = ["--zenoh-ca", str(gone), "--zenoh-cert", str(pki / "host.pem"), "--zenoh-key", str(pki / "host.key")]
    connect = [] if argv[0] == "router" else ["--connect", "tls/127.0.0.1:9"]
    # the message is the role's own preflight: a connect timeout would say "Timeout", after 30 s
    assert_usage_error(run_cli(*argv, *connect, *tls, timeout=60), "TLS file not found", f"tls.ca {gone}")
