"""Zenoh TLS, mutual TLS and the deployment's access control, on a real router and real sessions.

Everything over tls/127.0.0.1 with certificates from ``deepracing certs`` (launcher.certs). Each
attack from docs/deployment.md: a host without a client certificate, car B's controller sending
car A's commands, a controller declaring a server's liveliness token, an agent feeding frames of
another car; and that the allowed paths still deliver.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest

zenoh = pytest.importorskip("zenoh")
pytest.importorskip("cryptography")

from launcher.certs import ensure_ca, issue  # noqa: E402
from launcher.router import deployment_acl  # noqa: E402
from protocol import keys  # noqa: E402
from protocol.zenoh_config import ZenohSettings, ZenohTls  # noqa: E402
from tests.net_helpers import free_port  # noqa: E402

NAMES = ["router", "agent-A", "controller-A", "controller-B", "server-gpu0", "observer", "stranger"]


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("pki")
    ensure_ca(d)
    for n in NAMES:
        issue(d, n)
    return d


def _tls(pki: Path, cn: str | None, mtls: bool, ca: Path | None = None) -> ZenohTls:
    cert, key = (pki / f"{cn}.pem", pki / f"{cn}.key") if cn else (None, None)
    return ZenohTls(ca=ca or pki / "ca.pem", cert=cert, key=key, mtls=mtls)


def _router(pki: Path, mtls: bool, acl: dict | None = None):
    ep = f"tls/127.0.0.1:{free_port()}"
    s = ZenohSettings(mode="router", listen=[ep], tls=_tls(pki, "router", mtls), access_control=acl)
    return zenoh.open(zenoh.Config.from_json5(s.to_json5())), ep


def _client(pki: Path, ep: str, cn: str | None, mtls: bool = True, ca: Path | None = None):
    s = ZenohSettings(mode="client", connect=[ep], tls=_tls(pki, cn, mtls, ca), connect_timeout_ms=3000)
    return zenoh.open(zenoh.Config.from_json5(s.to_json5()))


def _delivered(pub_session, key: str, sub_session, sub_key: str | None = None, timeout_s: float = 2.0) -> bool:
    """Whether a put on ``key`` from one session reaches a subscriber in the other (retrying puts)."""
    got = threading.Event()
    sub = sub_session.declare_subscriber(sub_key or key, lambda s: str(s.key_expr) == key and got.set())
    try:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not got.is_set():
            pub_session.put(key, b"{}")
            got.wait(0.05)
        return got.is_set()
    finally:
        sub.undeclare()


def test_tls_link_carries_data_and_a_foreign_ca_is_refused(pki, tmp_path):
    router, ep = _router(pki, mtls=False)
    try:
        a, b = _client(pki, ep, None, mtls=False), _client(pki, ep, None, mtls=False)
        try:
            assert _delivered(a, "deepracing/v1/A/command", b)
        finally:
            a.close()
            b.close()
        other = ensure_ca(tmp_path / "other")  # a CA that did not sign the router's certificate
        with pytest.raises(zenoh.ZError):
            _client(pki, ep, None, mtls=False, ca=other.cert)
    finally:
        router.close()


def test_mutual_tls_refuses_a_host_without_a_client_certificate(pki, tmp_path):
    router, ep = _router(pki, mtls=True)
    try:
        with pytest.raises(zenoh.ZError):
            _client(pki, ep, None, mtls=False)  # trusts the router, presents nothing
        foreign = tmp_path / "foreign"  # a certificate from another CA
        ensure_ca(foreign)
        issue(foreign, "agent-A")
        s = ZenohSettings(
            mode="client",
            connect=[ep],
            connect_timeout_ms=3000,
            tls=ZenohTls(ca=pki / "ca.pem", cert=foreign / "agent-A.pem", key=foreign / "agent-A.key", mtls=True),
        )
        with pytest.raises(zenoh.ZError):
            zenoh.open(zenoh.Config.from_json5(s.to_json5()))
        ok = _client(pki, ep, "agent-A")
        ok.close()
    finally:
        router.close()


@pytest.fixture(scope="module")
def fleet(pki):
    router, ep = _router(pki, mtls=True, acl=deployment_acl(["A", "B"], ["gpu0"], observers=["observer"]))
    sessions = {cn: _client(pki, ep, cn) for cn in NAMES[1:]}
    yield sessions
    for s in sessions.values():
        s.close()
    router.close()


def test_the_allowed_paths_deliver(fleet):
    assert _delivered(fleet["controller-A"], keys.command("A"), fleet["agent-A"])
    assert _delivered(fleet["agent-A"], keys.frame("A"), fleet["server-gpu0"], keys.all_cars(keys.FRAME))
    assert _delivered(fleet["agent-A"], keys.telemetry("A"), fleet["controller-A"])
    assert _delivered(fleet["server-gpu0"], keys.prediction("A"), fleet["controller-A"])
    assert _delivered(fleet["controller-A"], keys.command("A"), fleet["observer"], f"{keys.ROOT}/**")


def test_car_b_controller_cannot_command_car_a(fleet):
    assert not _delivered(fleet["controller-B"], keys.command("A"), fleet["agent-A"])
    assert not _delivered(fleet["controller-B"], keys.command("A"), fleet["observer"], f"{keys.ROOT}/**")


def test_only_controllers_command_and_only_servers_predict(fleet):
    for who in ("agent-A", "stranger", "server-gpu0"):
        assert not _delivered(fleet[who], keys.command("A"), fleet["observer"], f"{keys.ROOT}/**"), who
    for who in ("controller-A", "agent-A", "stranger"):  # (a session's own subscriber would see its own put)
        assert not _delivered(fleet[who], keys.prediction("A"), fleet["observer"], f"{keys.ROOT}/**"), who


def test_an_agent_feeds_only_its_own_car(fleet):
    assert not _delivered(fleet["agent-A"], keys.frame("Z"), fleet["server-gpu0"], keys.all_cars(keys.FRAME))
    assert not _delivered(fleet["agent-A"], keys.frame("B"), fleet["server-gpu0"], keys.all_cars(keys.FRAME))
    assert not _delivered(fleet["controller-A"], keys.command("B"), fleet["observer"], f"{keys.ROOT}/**")
    # and receives only its own car's commands: B's legitimate commands do not reach agent A
    assert not _delivered(fleet["controller-B"], keys.command("B"), fleet["agent-A"], keys.all_cars(keys.COMMAND))


def test_only_a_server_can_declare_a_server(fleet):
    seen: list[str] = []
    sub = (
        fleet["controller-A"]
        .liveliness()
        # history: a token that reaches the router before this subscriber's declaration does is still
        # delivered (without it, under load, the real server's token was missed: a race, not the ACL)
        .declare_subscriber(keys.alive_pattern("server"), lambda s: seen.append(str(s.key_expr)), history=True)
    )
    try:
        fake = fleet["controller-B"].liveliness().declare_token(keys.alive("server", "fake"))
        fake2 = fleet["stranger"].liveliness().declare_token(keys.alive("server", "gpu1"))
        real = fleet["server-gpu0"].liveliness().declare_token(keys.alive("server", "gpu0"))
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and keys.alive("server", "gpu0") not in seen:
            time.sleep(0.05)
        time.sleep(0.3)
        assert set(seen) == {keys.alive("server", "gpu0")}, seen  # the history reply and the live one may both come
        # a server cannot pose as another server either
        other = fleet["server-gpu0"].liveliness().declare_token(keys.alive("server", "gpu9"))
        time.sleep(0.5)
        assert keys.alive("server", "gpu9") not in seen
        for t in (fake, fake2, real, other):
            t.undeclare()
    finally:
        sub.undeclare()


def test_a_controller_learns_of_a_server_that_was_there_first(fleet):
    """The controller's liveliness subscriber uses history: the router must answer it for real servers only."""
    real = fleet["server-gpu0"].liveliness().declare_token(keys.alive("server", "gpu0"))
    fake = fleet["stranger"].liveliness().declare_token(keys.alive("server", "evil"))
    try:
        time.sleep(0.5)
        seen: list[str] = []
        sub = (
            fleet["controller-A"]
            .liveliness()
            .declare_subscriber(keys.alive_pattern("server"), lambda s: seen.append(str(s.key_expr)), history=True)
        )
        deadline = time.monotonic() + 3
        while time.monotonic() < deadline and not seen:
            time.sleep(0.05)
        time.sleep(0.3)
        sub.undeclare()
        assert set(seen) == {keys.alive("server", "gpu0")}, seen  # the history reply and the live one may both come
        got = [
            str(r.ok.key_expr)
            for r in fleet["controller-A"].liveliness().get(keys.alive_pattern("server"), timeout=2)
            if r.ok
        ]
        assert got == [keys.alive("server", "gpu0")], got
    finally:
        real.undeclare()
        fake.undeclare()
