"""`deepracing server` as a user runs it: clear one-line errors, readiness, HTTP port, clean SIGINT exit."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import httpx

from inference_server.models.base import save_checkpoint
from tests.inference_server.serving_helpers import client_session, free_port, small_model, wait_for

CLI = [sys.executable, "-m", "launcher.main", "server"]


def test_user_mistakes_are_one_line_errors(tmp_path):
    missing = subprocess.run(
        [*CLI, "--checkpoint", str(tmp_path / "nope.pt")], capture_output=True, text=True, timeout=120
    )
    assert missing.returncode == 2 and "does not exist" in missing.stderr and "Traceback" not in missing.stderr
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    bad = subprocess.run([*CLI, "--checkpoint", str(junk)], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "could not be loaded" in bad.stderr and "Traceback" not in bad.stderr
    dev = subprocess.run([*CLI, "--device", "tpu"], capture_output=True, text=True, timeout=120)
    assert dev.returncode == 2 and "device" in dev.stderr and "Traceback" not in dev.stderr


def test_http_port_in_use_is_a_clear_error(tmp_path):
    import socket

    ckpt = tmp_path / "m.pt"
    save_checkpoint(ckpt, small_model("bezier_no3d"))
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        r = subprocess.run(
            [
                *CLI,
                "--checkpoint",
                str(ckpt),
                "--accel",
                "eager",
                "--http-port",
                str(port),
                "--listen",
                f"tcp/127.0.0.1:{free_port()}",
            ],
            capture_output=True,
            text=True,
            timeout=120,
        )
    assert r.returncode == 2 and "--http-port" in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_server_process_becomes_ready_serves_http_and_exits_cleanly_on_sigint(tmp_path):
    ckpt = tmp_path / "m.pt"
    save_checkpoint(ckpt, small_model("bezier_no3d"))
    zport, hport = free_port(), free_port()
    log = tmp_path / "server.log"
    # the output goes to a file, so that a server that does not exit still shows what it printed
    with log.open("w") as sink:
        proc = subprocess.Popen(
            [
                *CLI,
                "--checkpoint",
                str(ckpt),
                "--accel",
                "eager",
                "--listen",
                f"tcp/127.0.0.1:{zport}",
                "--http-port",
                str(hport),
                "--name",
                "cli",
                "--status-interval",
                "0.5",
            ],
            stdout=sink,
            stderr=subprocess.STDOUT,
            text=True,
            # as a non-interactive shell starts a background job: SIGINT ignored (launcher.main
            # restores it; without that this server printed its status for 30 s after the SIGINT)
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN),
        )
    try:
        session = client_session(zport)
        try:
            from protocol import keys

            assert wait_for(lambda: bool(list(session.liveliness().get(keys.alive("server", "cli"), timeout=0.5))), 60)
            assert httpx.get(f"http://127.0.0.1:{hport}/readyz").status_code == 200
            assert httpx.get(f"http://127.0.0.1:{hport}/v1/models").json()[0]["accel"] == "eager"
        finally:
            session.close()
        time.sleep(0.6)
        proc.send_signal(signal.SIGINT)
        t_sigint = time.monotonic()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
            raise AssertionError("no exit 30 s after SIGINT:\n" + log.read_text()) from None
        took = time.monotonic() - t_sigint
    finally:
        if proc.poll() is None:
            proc.kill()
    out = log.read_text()
    assert proc.returncode == 0, out
    assert "ready" in out and "pred/s" in out and "Traceback" not in out
    assert took < 10, f"{took:.1f} s from SIGINT to exit:\n{out}"
