"""The pad is left safe: a real ``deepracing agent`` process driving the simulator's virtual joystick
(protocol.shm.VirtualJoystick, the block the simulator reads) is stopped with SIGINT or SIGTERM, or
ends its ``--seconds``, while commands keep arriving, and a real controller stand-in process is
killed (SIGKILL) mid-drive. Each
time the joystick must end at the documented safe state: steering centred, throttle 0, brake at
``--safe-brake``, and stay there.

The controller stand-in is a separate Python process publishing full-throttle Commands on
keys.command(car) over Zenoh, as the controller does; a crashed controller and a killed one look
the same to the agent (its commands stop).
"""

from __future__ import annotations

import contextlib
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator

import pytest
from ca_helpers import PYTHON, REPO, zenoh_session

from protocol import keys
from protocol.messages import Command
from protocol.shm import VirtualJoystick
from tests.net_helpers import free_port

SAFE_BRAKE = 0.35
DEADMAN_MS = 150
DRIVE = (0.6, 1.0, 0.0)  # steer, throttle, brake while commanded
SAFE = (0.0, 0.0, SAFE_BRAKE)

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="the simulator's joystick is POSIX shared memory")


def _agent(instance: str, port: int, *extra: str) -> subprocess.Popen:
    cmd = [
        PYTHON, "-m", "launcher.main", "agent", "--frame-source", "none", "--no-udp",
        "--joystick", f"sim:{instance}", "--listen", f"tcp/127.0.0.1:{port}",
        "--safe-brake", str(SAFE_BRAKE), "--deadman-ms", str(DEADMAN_MS), "--status-interval", "0", *extra,
    ]  # fmt: skip
    return subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def _state(joy: VirtualJoystick) -> tuple[float, float, float]:
    s = joy.read()
    return (round(s.steer, 6), round(s.throttle, 6), round(s.brake, 6))


def _wait_for(joy: VirtualJoystick, want: tuple[float, float, float], timeout_s: float, proc=None) -> float:
    """Seconds until the joystick shows ``want``; fails on timeout or if ``proc`` died."""
    t0 = time.monotonic()
    while _state(joy) != want:
        if proc is not None and proc.poll() is not None:
            pytest.fail(f"agent exited {proc.returncode}: {proc.stderr.read()[-2000:]}")
        if time.monotonic() - t0 > timeout_s:
            pytest.fail(f"joystick shows {_state(joy)}, not {want}, after {timeout_s} s")
        time.sleep(0.002)
    return time.monotonic() - t0


class Commander:
    """Full-throttle commands every 10 ms from this process, until stopped (also while the agent
    shuts down: a command arriving then must not undo the safe state)."""

    def __init__(self, port: int) -> None:
        self.session = zenoh_session(connect=[f"tcp/127.0.0.1:{port}"])
        self.pub = self.session.declare_publisher(keys.command("0"), express=True)
        self._stop = threading.Event()
        self.sent = 0
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        steer, throttle, brake = DRIVE
        while not self._stop.is_set():
            self.sent += 1
            self.pub.put(Command(sequence=self.sent, steer=steer, throttle=throttle, brake=brake).to_bytes())
            time.sleep(0.01)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.session.close()


CONTROLLER = r"""
import sys, time
sys.path.insert(0, sys.argv[1])
import zenoh
from protocol import keys
from protocol.messages import Command
from protocol.zenoh_config import ZenohSettings
cfg = ZenohSettings(connect=[f"tcp/127.0.0.1:{sys.argv[2]}"])
session = zenoh.open(zenoh.Config.from_json5(cfg.to_json5()))
pub = session.declare_publisher(keys.command("0"), express=True)
i = 0
while True:
    i += 1
    pub.put(Command(sequence=i, steer=0.6, throttle=1.0, brake=0.0).to_bytes())
    time.sleep(0.01)
"""


@contextlib.contextmanager
def _driven_agent(*extra: str) -> Iterator[tuple[VirtualJoystick, subprocess.Popen, Commander]]:
    """An agent on a fresh virtual joystick, safe before its first command, then driven by a
    commander that keeps sending while the test stops the agent."""
    inst, port = uuid.uuid4().hex[:10], free_port()
    with VirtualJoystick(inst, create=True) as joy:
        joy.write(0.0, 0.0, 0.0)
        agent = _agent(inst, port, *extra)
        commander = None
        try:
            _wait_for(joy, SAFE, 60.0, agent)  # safe before the first command
            commander = Commander(port)
            _wait_for(joy, DRIVE, 30.0, agent)
            yield joy, agent, commander
        finally:
            if commander is not None:
                commander.close()
            if agent.poll() is None:
                agent.kill()
                agent.wait(10)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_agent_stopped_by_a_signal_leaves_the_brake_on(sig: signal.Signals) -> None:
    with _driven_agent() as (joy, agent, commander):
        agent.send_signal(sig)
        _, err = agent.communicate(timeout=30)
        assert agent.returncode == 0, err[-2000:]
        assert "final:" in err
        time.sleep(0.2)  # commands are still being sent: nobody may apply them any more
        assert commander.sent > 0
        assert _state(joy) == SAFE


def test_agent_ending_on_its_own_leaves_the_brake_on() -> None:
    """``--seconds``: the run ends by itself while commands are still arriving."""
    with _driven_agent("--seconds", "8") as (joy, agent, _commander):
        _, err = agent.communicate(timeout=60)
        assert agent.returncode == 0, err[-2000:]
        time.sleep(0.2)
        assert _state(joy) == SAFE


def test_killed_controller_trips_the_deadman_to_the_brake() -> None:
    inst, port = uuid.uuid4().hex[:10], free_port()
    with VirtualJoystick(inst, create=True) as joy:
        agent = _agent(inst, port)
        controller = None
        try:
            _wait_for(joy, SAFE, 60.0, agent)
            controller = subprocess.Popen([PYTHON, "-c", CONTROLLER, str(REPO), str(port)], cwd=REPO)
            _wait_for(joy, DRIVE, 30.0, agent)
            time.sleep(0.3)  # driving steadily
            assert _state(joy) == DRIVE
            controller.kill()  # SIGKILL: no goodbye, the commands just stop
            controller.wait(10)
            took = _wait_for(joy, SAFE, 5.0, agent)
            assert took < 2.0, took  # 150 ms deadman plus scheduling on a loaded 2-core box
            time.sleep(0.5)  # and it stays safe (re-applied every 100 ms while tripped)
            assert _state(joy) == SAFE and agent.poll() is None
            agent.send_signal(signal.SIGINT)
            _, err = agent.communicate(timeout=30)
            assert agent.returncode == 0, err[-2000:]
            assert '"deadman_trips": 1' in err
            assert _state(joy) == SAFE
        finally:
            if controller is not None and controller.poll() is None:
                controller.kill()
            if agent.poll() is None:
                agent.kill()
                agent.wait(10)


def test_stale_and_reordered_commands_are_never_applied() -> None:
    """After a link cut the queued commands arrive in a burst: those whose frame is older than the
    age limit, or older than the last applied command's frame, must not reach the pad."""
    import time
    import uuid

    import pytest

    from capture_agent.joystick import open_backend
    from capture_agent.joystick.deadman import CommandApplier, DeadmanSettings
    from protocol.messages import Command
    from protocol.shm import VirtualJoystick

    name = uuid.uuid4().hex[:12]
    now = time.monotonic_ns()

    def cmd(seq: int, steer: float, age_ms: float, safe: bool = False) -> Command:
        return Command(
            sequence=seq, steer=steer, throttle=0.25, brake=0.0, safe=safe,
            capture_time_ns=None if safe else now - int(age_ms * 1e6),
        )  # fmt: skip

    with VirtualJoystick(name, create=True) as joy:
        applier = CommandApplier(open_backend(f"sim:{name}"), deadman=DeadmanSettings(max_command_age_ms=300.0))
        try:
            applier.command(cmd(1, 0.5, 10), now)
            for i, age in enumerate((900, 800, 700, 600)):  # the burst queued behind a 1 s cut
                applier.command(cmd(2 + i, -0.875, age), now)
            assert joy.read().steer == 0.5 and applier.dropped_stale == 4
            applier.command(cmd(6, -0.375, 50), now)  # fresh, but from a frame older than the one applied
            assert joy.read().steer == 0.5 and applier.dropped_reordered == 1
            applier.command(cmd(7, 0.25, 5), now)  # a newer frame
            assert joy.read().steer == 0.25
            applier.command(cmd(8, 0.0, 0, safe=True), now)  # a safe command has no frame: always applied
            st = joy.read()
            assert applier.applied == 3 and (st.steer, st.throttle) == (0.0, pytest.approx(0.25))
        finally:
            applier.close()
        # 0 = no age limit (a lockstep world waits for the model)
        lockstep = CommandApplier(open_backend(f"sim:{name}"), deadman=DeadmanSettings(max_command_age_ms=0.0))
        try:
            lockstep.command(cmd(1, -0.75, 5000), now)
            assert lockstep.applied == 1 and joy.read().steer == -0.75
        finally:
            lockstep.close()
