"""The real ``deepracing controller`` through ``deepracing router`` over mutual TLS with the fleet ACL.

The roles' own flags (``--mode client --connect tls/... --zenoh-ca/--zenoh-cert/--zenoh-key
--zenoh-mtls``) reach the session, the router lets car A's controller command car A, and a
controller holding car B's certificate that claims car A is not heard.
"""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

import pytest

zenoh = pytest.importorskip("zenoh")
pytest.importorskip("cryptography")

from launcher.certs import ensure_ca, issue  # noqa: E402
from protocol import keys  # noqa: E402
from protocol.zenoh_config import ZenohSettings, ZenohTls  # noqa: E402
from tests.launcher.cli_helpers import CLI  # noqa: E402
from tests.net_helpers import free_port, start_logged, wait_line  # noqa: E402


def _tls_flags(pki: Path, cn: str) -> list[str]:
    return ["--zenoh-ca", str(pki / "ca.pem"), "--zenoh-cert", str(pki / f"{cn}.pem"), "--zenoh-key", str(pki / f"{cn}.key"), "--zenoh-mtls"]  # fmt: skip


def _start(args: list[str]) -> tuple[subprocess.Popen, list[str]]:
    return start_logged([*CLI, *args])


def _stop(p: subprocess.Popen) -> None:
    if p.poll() is None:
        p.terminate()
        try:
            p.wait(20)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)


def test_controller_cli_through_the_secure_router(tmp_path):
    pki = tmp_path / "pki"
    ensure_ca(pki)
    for cn in ("router", "agent-A", "controller-A", "controller-B"):
        issue(pki, cn)
    ep = f"tls/127.0.0.1:{free_port()}"
    router, rout = _start(
        ["router", "--listen", ep, *_tls_flags(pki, "router"), "--cars", "A", "B", "--servers", "gpu0"]
    )
    procs = [router]
    agent = None
    try:
        wait_line(router, rout, "access control on")
        s = ZenohSettings(mode="client", connect=[ep], tls=ZenohTls(ca=pki / "ca.pem", cert=pki / "agent-A.pem", key=pki / "agent-A.key", mtls=True))  # fmt: skip
        agent = zenoh.open(zenoh.Config.from_json5(s.to_json5()))
        got: list[float] = []
        agent.declare_subscriber(keys.command("A"), lambda _s: got.append(time.monotonic()))

        def controller(cn: str) -> tuple[subprocess.Popen, list[str]]:
            p, out = _start(["controller", "--car", "A", "--mode", "client", "--connect", ep, *_tls_flags(pki, cn), "--status-interval", "0"])  # fmt: skip
            procs.append(p)
            return p, out

        impostor, iout = controller("controller-B")  # car B's credentials, claiming car A
        deadline = time.monotonic() + 30  # until it says it runs, then 2 s of its commands
        while time.monotonic() < deadline and not any("controller" in ln and "car A" in ln for ln in iout):
            if impostor.poll() is not None:
                break
            time.sleep(0.05)
        time.sleep(2.0)
        assert impostor.poll() is None, iout
        assert got == [], f"car B's controller commanded car A: {len(got)} commands"
        _stop(impostor)

        legit, lout = controller("controller-A")
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and len(got) < 10:
            assert legit.poll() is None, lout
            time.sleep(0.05)
        assert len(got) >= 10, lout
    finally:
        if agent is not None:
            agent.close()
        for p in procs:
            _stop(p)
