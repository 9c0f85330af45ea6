"""``deepracing router``, ``deepracing certs`` and the server's refusals, as a user runs them."""

from __future__ import annotations

import json
import threading

import pytest

from tests.launcher.cli_helpers import CLI, assert_usage_error, run_cli
from tests.net_helpers import free_port, start_logged, wait_line


def test_server_refuses_an_open_http_api_without_a_token():
    assert_usage_error(run_cli("server", "--http-host", "0.0.0.0", "--http-port", "0"), "0.0.0.0", "--token")
    assert_usage_error(
        run_cli("server", "--no-http", "--listen", "tcp/0.0.0.0:0"), "tcp/0.0.0.0:0", "beyond loopback", "--token"
    )


def test_print_config_is_a_zenohd_config_with_the_fleet_acl():
    pytest.importorskip("zenoh")
    import zenoh

    r = run_cli(
        "router",
        "--listen",
        "tls/0.0.0.0:7448",
        "--zenoh-ca",
        "/etc/deepracing/pki/ca.pem",
        "--zenoh-cert",
        "/etc/deepracing/pki/router.pem",
        "--zenoh-key",
        "/etc/deepracing/pki/router.key",
        "--zenoh-mtls",
        "--cars",
        "A",
        "B",
        "--servers",
        "gpu0",
        "--print-config",
    )
    assert r.returncode == 0, r.stderr
    cfg = json.loads(r.stdout)
    assert cfg["mode"] == "router" and cfg["listen"]["endpoints"] == ["tls/0.0.0.0:7448"]
    assert cfg["transport"]["link"]["tls"]["enable_mtls"] is True
    acl = cfg["access_control"]
    assert acl["default_permission"] == "deny"
    assert {s["cert_common_names"][0] for s in acl["subjects"]} == {
        "agent-A",
        "controller-A",
        "agent-B",
        "controller-B",
        "server-gpu0",
    }
    zenoh.Config.from_json5(r.stdout)  # zenoh (and so zenohd) reads it


def test_acl_without_mutual_tls_is_refused():
    assert_usage_error(run_cli("router", "--cars", "A", "--print-config"), "mutual TLS")


def test_router_runs_on_its_listen_endpoint_and_reads_zenohd_files(tmp_path):
    pytest.importorskip("zenoh")
    import zenoh

    from protocol.zenoh_config import ZenohSettings

    port = free_port()
    conf = tmp_path / "router.json5"
    conf.write_text(f'{{ // zenohd format\n  mode: "router", listen: {{ endpoints: ["tcp/127.0.0.1:{port}"] }} }}\n')
    p, lines = start_logged([*CLI, "router", "--config", str(conf)])
    try:
        assert f"tcp/127.0.0.1:{port}" in wait_line(p, lines, "listening on"), lines
        ep = [f"tcp/127.0.0.1:{port}"]
        a = zenoh.open(zenoh.Config.from_json5(ZenohSettings(mode="client", connect=ep).to_json5()))
        b = zenoh.open(zenoh.Config.from_json5(ZenohSettings(mode="client", connect=ep).to_json5()))
        try:
            got = threading.Event()
            b.declare_subscriber("deepracing/v1/r/command", lambda _s: got.set())
            for _ in range(100):
                a.put("deepracing/v1/r/command", b"{}")
                if got.wait(0.05):
                    break
            assert got.is_set(), "no data through deepracing router"
        finally:
            a.close()
            b.close()
    finally:
        p.terminate()
        assert p.wait(15) == 0


def test_certs_writes_a_ca_and_host_certificates(tmp_path):
    pytest.importorskip("cryptography")
    from cryptography import x509
    from cryptography.hazmat.primitives.serialization import Encoding

    r = run_cli("certs", str(tmp_path), "router=router.lan,10.0.0.1", "agent-A")
    assert r.returncode == 0, r.stderr
    ca = x509.load_pem_x509_certificate((tmp_path / "ca.pem").read_bytes())
    router = x509.load_pem_x509_certificate((tmp_path / "router.pem").read_bytes())
    assert router.issuer == ca.subject
    assert router.subject.get_attributes_for_oid(x509.oid.NameOID.COMMON_NAME)[0].value == "router"
    san = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert san.get_values_for_type(x509.DNSName) == ["router.lan"]
    assert (tmp_path / "agent-A.key").stat().st_mode & 0o077 == 0, "private keys are for their owner only"
    again = run_cli("certs", str(tmp_path), "controller-A")  # the CA is reused, not replaced
    assert again.returncode == 0 and (tmp_path / "ca.pem").read_bytes() == ca.public_bytes(Encoding.PEM)


def test_a_zenohd_file_with_tls_plus_the_fleet_flags_starts_with_access_control(tmp_path):
    pytest.importorskip("cryptography")
    from launcher.certs import ensure_ca, issue

    ca, router = ensure_ca(tmp_path), issue(tmp_path, "router")
    port = free_port()
    conf = tmp_path / "router.json5"
    conf.write_text(
        f"""{{
  mode: "router",
  listen: {{ endpoints: ["tls/127.0.0.1:{port}"] }},
  scouting: {{ multicast: {{ enabled: false }} }},
  transport: {{ link: {{ tls: {{
    root_ca_certificate: "{ca.cert}", listen_certificate: "{router.cert}", listen_private_key: "{router.key}",
    enable_mtls: true,
  }} }} }},
}}
"""
    )
    p, lines = start_logged([*CLI, "router", "--config", str(conf), "--cars", "A", "--servers", "gpu0"])
    try:
        assert f"tls/127.0.0.1:{port}" in wait_line(p, lines, "access control on"), lines
    finally:
        p.terminate()
        assert p.wait(15) == 0
