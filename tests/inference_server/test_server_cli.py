"""`deepracing server` as a user runs it: clear one-line errors, readiness, HTTP port, clean SIGINT exit."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import httpx

from inference_server.models.base import save_checkpoint
from tests.inference_server.serving_helpers import client_session, small_model
from tests.launcher.cli_helpers import assert_usage_error, run_cli
from tests.net_helpers import free_port, wait_for

CLI = [sys.executable, "-m", "launcher.main", "server"]


def test_user_mistakes_are_one_line_errors(tmp_path):
    missing = run_cli("server", "--checkpoint", str(tmp_path / "nope.pt"))
    assert_usage_error(missing, "does not exist")
    dev = run_cli("server", "--device", "tpu")
    assert_usage_error(dev, "device")


def test_a_file_that_is_not_a_checkpoint_is_one_line(tmp_path):
    import torch

    junk = tmp_path / "junk.pt"
    junk.write_bytes(bytes(range(256)) * 4)  # random bytes
    assert_usage_error(run_cli("server", "--checkpoint", str(junk)), f"{junk} is not a DeepRacing checkpoint")
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)  # a torch file, but someone else's
    assert_usage_error(run_cli("server", "--checkpoint", str(other)), f"{other} is not a DeepRacing checkpoint")


def test_bad_endpoints_and_numbers_name_the_flag():
    assert_usage_error(run_cli("server", "--connect", "foo:bar"), "--connect", "foo:bar", "PROTOCOL/ADDRESS")
    assert_usage_error(run_cli("server", "--listen", "tcp/127.0.0.1:99999"), "--listen", "PORT in 0–65535")
    assert_usage_error(run_cli("server", "--listen", "tcp/127.0.0.1"), "--listen", "HOST:PORT")
    assert_usage_error(run_cli("server", "--http-port", "70000"), "--http-port", "70000")
    assert_usage_error(run_cli("server", "--max-batch", "0"), "--max-batch", "positive integer")
    assert_usage_error(run_cli("server", "--deadline-ms", "soon"), "--deadline-ms", "'soon' is not a number")


def _busy_port():
    import socket

    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen()
    return busy, busy.getsockname()[1]


def test_ports_in_use_are_clear_errors_before_the_model_loads(tmp_path):
    ckpt = tmp_path / "m.pt"
    save_checkpoint(ckpt, small_model("bezier_no3d"))
    busy, port = _busy_port()
    with busy:
        base = ["server", "--checkpoint", str(ckpt), "--accel", "eager"]
        http = run_cli(*base, "--http-port", str(port), "--listen", f"tcp/127.0.0.1:{free_port()}")
        assert_usage_error(http, "--http-port", f"port {port}", "already in use")
        zen = run_cli(*base, "--http-port", "0", "--listen", f"tcp/127.0.0.1:{port}")
        assert_usage_error(zen, "--listen", f"port {port}", "already in use")
    for r in (http, zen):
        assert "loading" not in r.stdout, r.stdout  # said before the model was loaded and timed


def test_unreachable_endpoints_are_clear_errors_before_the_model_loads(tmp_path):
    ckpt = tmp_path / "m.pt"
    save_checkpoint(ckpt, small_model("bezier_no3d"))
    base = ["server", "--checkpoint", str(ckpt), "--accel", "eager", "--http-port", "0"]
    client = run_cli(*base, "--mode", "client", "--connect", f"tcp/127.0.0.1:{free_port()}")
    assert_usage_error(client, "cannot open the Zenoh session", "mode client")
    host = run_cli(*base, "--http-host", "999.1.1.1", "--listen", f"tcp/127.0.0.1:{free_port()}")
    assert_usage_error(host, "--http-port", "cannot resolve host '999.1.1.1'")
    for r in (client, host):
        assert "loading" not in r.stdout, r.stdout


def test_http_listens_from_the_start_and_readyz_is_503_until_warm(tmp_path):
    """A real uvicorn: 503 while loading (and /healthz answers), /v1/models 503, then 200 once ready."""
    from inference_server.service import InferenceService
    from tests.inference_server.serving_helpers import settings

    zport = free_port()
    svc = InferenceService(
        settings(zport, http=True, http_port=0, warmup_iters=1), model=small_model("bezier_no3d"), load=False
    )
    try:
        svc.open_http()
        url = f"http://127.0.0.1:{svc.http.port}"
        r = httpx.get(f"{url}/readyz")
        assert r.status_code == 503 and r.json()["status"] == "loading" and not r.json()["ready"]
        assert httpx.get(f"{url}/healthz").status_code == 200
        assert httpx.get(f"{url}/v1/models").status_code == 503
        svc.load()
        assert httpx.get(f"{url}/readyz").status_code == 503
        svc.start()
        r = httpx.get(f"{url}/readyz")
        assert r.status_code == 200 and r.json()["status"] == "ready"
        assert httpx.get(f"{url}/v1/models").status_code == 200
    finally:
        svc.stop()


def test_server_process_answers_503_while_loading_then_200(tmp_path):
    ckpt = tmp_path / "m.pt"
    save_checkpoint(ckpt, small_model("bezier"))
    hport = free_port()
    cmd = [*CLI, "--checkpoint", str(ckpt), "--accel", "eager", "--http-port", str(hport)]
    cmd += ["--listen", f"tcp/127.0.0.1:{free_port()}", "--warmup-iters", "30", "--status-interval", "0"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    seen: list[int] = []
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None and 200 not in seen:
            try:
                code = httpx.get(f"http://127.0.0.1:{hport}/readyz", timeout=2).status_code
                if code == 503:
                    assert httpx.get(f"http://127.0.0.1:{hport}/healthz", timeout=2).status_code == 200
                if not seen or seen[-1] != code:
                    seen.append(code)
            except httpx.TransportError:
                pass
            time.sleep(0.02)
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            _, err = proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            _, err = proc.communicate(timeout=10)
    assert seen == [503, 200], (seen, err)
    assert proc.returncode == 0, err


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
