"""Fault tests with real processes on loopback: the server dies mid-run and comes back."""

from __future__ import annotations

import signal
import time

import pytest

from inference_server.models.base import save_checkpoint
from launcher.demo import stop_roles
from tests.inference_server.serving_helpers import small_model, wait_for
from tests.launcher.loop_helpers import CommandLog, Feeder, open_router, start_role, wait_alive


@pytest.fixture
def small_checkpoint(tmp_path):
    path = tmp_path / "small_bezier.pt"
    save_checkpoint(path, small_model("bezier_no3d"))
    return path


def test_killed_server_means_safe_commands_within_100ms_and_driving_resumes_with_a_new_server(
    tmp_path, small_checkpoint
):
    router, ep = open_router()
    car = "fault"
    server_argv = [
        "server",
        "--checkpoint",
        str(small_checkpoint),
        "--accel",
        "eager",
        "--no-http",
        "--name",
        "s1",
        "--warmup-iters",
        "1",
        "--threads",
        "1",
        "--connect",
        ep,
    ]
    server = start_role("server", server_argv, tmp_path)
    controller = start_role(
        "controller", ["controller", "--car", car, "--connect", ep, "--status-interval", "0"], tmp_path
    )
    roles = [controller, server]
    commands = CommandLog(router, car)
    feeder = Feeder(router, car).start()
    try:
        wait_alive(router, "server", "s1", server)
        wait_alive(router, "controller", car, controller)
        t_ready = time.monotonic_ns()
        assert wait_for(lambda: sum(not c.safe for _, c in commands.since(t_ready)) >= 30, 30), controller.tail()
        t_kill = time.monotonic_ns()
        server.signal(signal.SIGKILL)
        assert wait_for(lambda: any(c.safe for _, c in commands.since(t_kill)), 5)
        first_safe = next(t for t, c in commands.since(t_kill) if c.safe)
        reaction_ms = (first_safe - t_kill) / 1e6
        print(f"first safe command {reaction_ms:.1f} ms after the server was killed")
        assert reaction_ms <= 100.0
        time.sleep(0.3)
        later = commands.since(first_safe + 150_000_000)
        assert later and all(c.safe for _, c in later)  # and it stays safe while no server is alive
        server2 = start_role("server", server_argv("s2"), tmp_path)
        roles.append(server2)
        wait_alive(router, "server", "s2", server2)
        t_back = time.monotonic_ns()
        assert wait_for(lambda: sum(not c.safe for _, c in commands.since(t_back)) >= 10, 30), controller.tail()
    finally:
        feeder.stop()
        commands.close()
        stop_roles(roles)
        router.close()
