"""The files in deploy/ load as the roles read them, and the secure settings are really in them."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from protocol.errors import UsageError

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
DOC = Path(__file__).resolve().parents[2] / "docs" / "deployment.md"


def test_server_config_is_a_tls_client_of_the_router_and_needs_its_token(monkeypatch):
    from inference_server.config import load_settings

    monkeypatch.delenv("DEEPRACING_SERVER_TOKEN", raising=False)
    s = load_settings(DEPLOY / "server.toml")
    assert s.zenoh.effective_mode == "client" and s.zenoh.listen == []
    assert all(ep.startswith("tls/") for ep in s.zenoh.connect)
    assert s.zenoh.tls.mtls and s.tls_cert is not None
    with pytest.raises(UsageError, match="token"):
        s.check_exposure()
    monkeypatch.setenv("DEEPRACING_SERVER_TOKEN", "from-the-unit's-environment-file")
    load_settings(DEPLOY / "server.toml").check_exposure()


@pytest.mark.parametrize(
    ("name", "module", "cert"), [("controller", "controller", "controller-A"), ("agent", "capture_agent", "agent-A")]
)
def test_car_roles_are_mtls_clients_listening_nowhere(name, module, cert):
    import importlib

    s = importlib.import_module(f"{module}.config").load_settings(DEPLOY / f"{name}.toml")
    assert s.car == "A"
    if name == "agent":  # the game's telemetry from this host only
        assert (s.udp_host, s.udp_port) == ("127.0.0.1", 20777)
    assert s.zenoh.effective_mode == "client" and s.zenoh.listen == []
    assert s.zenoh.tls.mtls and s.zenoh.tls.cert.name == f"{cert}.pem"


def test_router_file_is_a_zenoh_config_with_only_the_tls_listener():
    zenoh = pytest.importorskip("zenoh")
    cfg = zenoh.Config.from_file(str(DEPLOY / "router.json5"))
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tls/0.0.0.0:7448"]
    assert json.loads(cfg.get_json("transport/link/tls/enable_mtls")) is True
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False


def test_units_start_the_roles_from_the_deploy_files():
    units = {p.name: p.read_text() for p in DEPLOY.glob("*.service")}
    assert set(units) == {"deepracing-router.service", "deepracing-server.service", "deepracing-controller@.service"}
    assert "deepracing router --config /etc/deepracing/router.json5 --cars $CARS" in units["deepracing-router.service"]
    assert "EnvironmentFile=/etc/deepracing/server.env" in units["deepracing-server.service"]


def test_the_deployment_page_lists_every_port():
    text = DOC.read_text()
    for port in ("7448", "8443", "20777", "7447", "8080"):
        assert f"| {port}" in text or f"`{port}`" in text, port


def _dockerfile() -> dict[str, list[str]]:
    """deploy/Dockerfile.server as instruction → arguments (continuation lines joined, comments dropped)."""
    text = (DEPLOY / "Dockerfile.server").read_text().replace("\\\n", " ")
    out: dict[str, list[str]] = {}
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            word, _, rest = line.partition(" ")
            out.setdefault(word.upper(), []).append(rest.strip())
    return out


def _doc_ports(host: str) -> set[int]:
    """The ports the deployment page's table lists for ``host`` (its first column)."""
    ports = set()
    for line in DOC.read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) > 2 and cells[0] == host:
            ports.add(int(cells[1].strip("`")))
    return ports


def test_the_server_container_exposes_the_documented_ports_and_checks_a_real_health_path():
    import re

    from inference_server.config import ServerSettings
    from inference_server.http_api import build_app
    from inference_server.service import InferenceService

    d = _dockerfile()
    assert d["FROM"] == ["python:3.11-slim"]
    assert any("/whl/cpu" in a for a in d["ARG"])  # CPU torch unless --build-arg TORCH_INDEX says otherwise
    assert any('pip install ".[server]"' in r for r in d["RUN"])
    assert d["USER"] and all(u not in ("root", "0") for u in d["USER"])
    exposed = {int(p.split("/")[0]) for a in d["EXPOSE"] for p in a.split()}
    assert exposed == _doc_ports("GPU box") == {8443}
    # the ports match what deploy/server.toml has the server listen on: HTTPS 8443, no Zenoh listener
    from inference_server.config import load_settings

    s = load_settings(DEPLOY / "server.toml")
    assert {s.http_port} == exposed and s.zenoh.listen == []
    (check,) = d["HEALTHCHECK"]
    url = re.search(r"https?://127\.0\.0\.1:(\d+)(/[a-z]+)", check)
    assert url and int(url.group(1)) == s.http_port and url.group(1) in {str(p) for p in exposed}
    app = build_app(InferenceService(ServerSettings(), load=False))
    paths = {getattr(r, "path", None) for r in app.routes}
    assert url.group(2) == "/healthz" and url.group(2) in paths
    assert d["ENTRYPOINT"] == ['["deepracing", "server"]']
    assert d["STOPSIGNAL"] == ["SIGINT"]  # the server's clean shutdown, as in the systemd unit
