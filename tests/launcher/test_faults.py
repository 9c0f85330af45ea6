"""Fault tests with real processes on loopback: the server dies mid-run and comes back."""

from __future__ import annotations

import signal
import time
import uuid

import pytest

from inference_server.models.base import save_checkpoint
from launcher.demo_roles import stop_roles
from protocol import keys
from protocol.frame_codec import encode_frame
from protocol.messages import FrameMeta
from protocol.shm import VirtualJoystick
from tests.inference_server.serving_helpers import small_model
from tests.launcher.loop_helpers import CommandLog, Feeder, open_router, start_role, wait_alive
from tests.net_helpers import wait_for


def _spray_garbage(session) -> None:
    """Malformed frames of every kind on two cars' frame keys, from a real Zenoh publisher."""
    import numpy as np

    rng = np.random.default_rng(7)
    good = encode_frame(
        FrameMeta(frame_id=1, capture_time_ns=1, width=200, height=66), np.zeros((66, 200, 3), np.uint8)
    )
    junk = [
        b"",
        b"DRF1",
        rng.bytes(40),
        rng.bytes(5000),
        good[:-1],
        good + b"x",
        b"XXXX" + good[4:],
        good[:4] + bytes([9]) + good[5:],
        encode_frame(FrameMeta(frame_id=2, capture_time_ns=2, width=10, height=10), np.zeros((10, 10, 3), np.uint8)),
    ]
    for car in ("junk", "fault"):
        pub = session.declare_publisher(keys.frame(car))
        for payload in junk * 5:
            pub.put(payload)
        pub.undeclare()


@pytest.fixture
def small_checkpoint(tmp_path):
    path = tmp_path / "small_bezier.pt"
    save_checkpoint(path, small_model("bezier_no3d"))
    return path


def test_killed_server_means_safe_commands_at_once_and_driving_resumes_with_a_new_server(tmp_path, small_checkpoint):
    router, ep = open_router()
    car = "fault"

    def server_argv(name: str) -> list[str]:
        return [
            "server",
            "--checkpoint",
            str(small_checkpoint),
            "--accel",
            "eager",
            "--no-http",
            "--name",
            name,
            "--warmup-iters",
            "1",
            "--threads",
            "1",
            "--connect",
            ep,
        ]

    server = start_role("server", server_argv("s1"), tmp_path)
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
        _spray_garbage(router)
        t_garbage = time.monotonic_ns()
        assert wait_for(lambda: sum(not c.safe for _, c in commands.since(t_garbage)) >= 30, 10), server.tail()
        assert server.alive()
        t_kill = time.monotonic_ns()
        server.signal(signal.SIGKILL)
        assert wait_for(lambda: any(c.safe for _, c in commands.since(t_kill)), 5)
        first_safe = next(t for t, c in commands.since(t_kill) if c.safe)
        reaction_ms = (first_safe - t_kill) / 1e6
        still_normal = [c for t, c in commands.since(t_kill) if t < first_safe]
        print(
            f"first safe command {reaction_ms:.1f} ms after the server was killed, {len(still_normal)} normal before it"
        )
        # at once, counted in the controller's own commands: the last prediction turns stale 100 ms
        # (6 ticks at 60 Hz) after its capture and the liveliness token goes sooner, plus a few in
        # flight; the wall-clock bound is one a loaded 2-core box keeps
        assert len(still_normal) <= 10, still_normal
        assert reaction_ms < 1000.0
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


def test_killed_controller_means_the_agents_deadman_releases_the_joystick(tmp_path, small_checkpoint):
    router, ep = open_router()
    car, inst = "deadman", uuid.uuid4().hex[:12]
    joy = VirtualJoystick(inst, create=True)  # the simulator's joystick block (the agent attaches to it)
    server = start_role(
        "server",
        [
            "server",
            "--checkpoint",
            str(small_checkpoint),
            "--accel",
            "eager",
            "--no-http",
            "--name",
            "sd",
            "--warmup-iters",
            "1",
            "--threads",
            "1",
            "--connect",
            ep,
        ],
        tmp_path,
    )
    controller = start_role(
        "controller", ["controller", "--car", car, "--connect", ep, "--status-interval", "0"], tmp_path
    )
    agent = start_role(
        "agent",
        [
            "agent",
            "--car",
            car,
            "--frame-source",
            "none",
            "--no-udp",
            "--joystick",
            f"sim:{inst}",
            "--status-interval",
            "0",
            "--connect",
            ep,
        ],
        tmp_path,
    )
    roles = [controller, agent, server]
    commands = CommandLog(router, car)
    feeder = Feeder(router, car).start()  # frames + telemetry of the car, as an agent with a screen would send
    try:
        wait_alive(router, "server", "sd", server)
        wait_alive(router, "agent", car, agent)
        wait_alive(router, "controller", car, controller)
        # driving: the joystick follows non-safe commands (throttle or steer, no safe brake)
        assert wait_for(lambda: sum(not c.safe for _, c in commands.items) >= 20, 30), controller.tail()
        assert wait_for(lambda: joy.read().brake != 0.5 or joy.read().throttle > 0, 5)
        before = joy.read()
        t_kill = time.monotonic_ns()
        controller.signal(signal.SIGKILL)
        # A command's write steps the joystick's sequence; the deadman's write does not (new_step=False).
        # Its values alone tell nothing: the controller's safe command is the same (0, 0, 0.5), and one
        # may be in flight at the kill (a loaded box makes the controller go safe on stale telemetry).
        released = None
        cmd_seq, cmd_write_ns = before.sequence, before.write_time_ns  # the last command's write seen
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline:
            st = joy.read()
            if st.sequence != cmd_seq:
                cmd_seq, cmd_write_ns = st.sequence, st.write_time_ns
            elif st.write_time_ns > max(t_kill, cmd_write_ns):
                assert (st.steer, st.throttle, st.brake) == (0.0, 0.0, 0.5), st  # the deadman's safe output
                released = st
                break
            time.sleep(0.001)
        assert released is not None, agent.tail()
        since_kill = (released.write_time_ns - t_kill) / 1e6
        since_last = (released.write_time_ns - cmd_write_ns) / 1e6
        print(
            f"deadman released {since_kill:.1f} ms after the kill, {since_last:.1f} ms after the last command "
            f"written (joystick before: {before})"
        )
        # the deadman fires 200 ms after the last command the agent received, which it wrote just after:
        # so not early (the slack is the agent's receive → write time under load), and then only
        # scheduling delay, well under 1 s even on a loaded 2-core box
        assert since_last >= 200.0 - 50.0, since_last
        assert since_kill < 1000.0, since_kill
    finally:
        feeder.stop()
        commands.close()
        stop_roles(roles)
        joy.close()
        router.close()
