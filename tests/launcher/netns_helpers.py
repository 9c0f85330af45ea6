"""Network namespaces for the multi-host test, and the two programs it runs inside them.

``Lab`` makes one namespace per host, each with its own ``eth0`` and address on 10.77.0.0/24,
joined by a bridge that lives in a namespace of its own (nothing is added to the host's own
network). Names carry this process's pid, so parallel runs do not collide, and ``close()``
removes everything even after a failure.

Run as a module, this file is a program for one namespace host:

* ``monitor``: an observer (its certificate is given to the router's ``--observers``) that logs,
  one JSON line each, car A's commands, predictions and telemetry, anything under the fake car's
  and car B's keys, every liveliness change, and its own predict queries without / with a wrong /
  with the right token;
* ``rogue``: tries each attack of issue 14 with one certificate (or none) and writes what it got;
* ``arpwatch``: logs every ARP packet on the host's ``eth0`` (``ArpLog`` reads it), so that a
  recovery figure can tell the kernel's own wait for a neighbour from ours.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
SUBNET = "10.77.0"
ROGUE_STEER = -0.777  # the value a rogue's commands carry: seen on the joystick would mean it got through
ROGUE_MODEL = "rogue"


def namespaces_unavailable() -> str | None:
    """Why network namespaces cannot be made here (None: they can)."""
    if not sys.platform.startswith("linux"):
        return "network namespaces are Linux only"
    if os.geteuid() != 0:
        return "needs root to create network namespaces (CI runs as root)"
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2)"
    probe = f"drprobe{os.getpid()}"
    r = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if r.returncode != 0:
        return f"`ip netns add` failed: {r.stderr.strip() or r.returncode}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


def _die_with_parent() -> None:  # in the child before exec: no orphans if the test process is killed
    with contextlib.suppress(Exception):
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG


class Proc:
    """One process in a namespace, its output in a log file."""

    def __init__(self, name: str, cmd: list[str], log_path: Path):
        self.name, self.log_path = name, log_path
        self._log = open(log_path, "wb")  # noqa: SIM115 - open for the child's lifetime
        self.proc = subprocess.Popen(
            cmd,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            cwd=REPO,
            env=dict(os.environ, PYTHONUNBUFFERED="1"),
            start_new_session=True,
            preexec_fn=_die_with_parent,
        )

    def alive(self) -> bool:
        return self.proc.poll() is None

    def signal(self, sig: int) -> None:
        if self.alive():
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, sig)

    def text(self) -> str:
        with contextlib.suppress(OSError):
            return self.log_path.read_text(errors="replace")
        return ""

    def tail(self, n: int = 20) -> str:
        return f"--- {self.name} ---\n" + "\n".join(self.text().splitlines()[-n:])

    def wait_line(self, needle: str, timeout_s: float) -> str:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for ln in self.text().splitlines():
                if needle in ln:
                    return ln
            if not self.alive():
                break
            time.sleep(0.05)
        raise AssertionError(f"{self.name}: no {needle!r} within {timeout_s} s\n{self.tail()}")

    def stop(self, grace_s: float = 5.0) -> int | None:
        self.signal(signal.SIGINT)
        try:
            self.proc.wait(grace_s)
        except subprocess.TimeoutExpired:
            self.signal(signal.SIGKILL)
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(3)
        self._log.close()
        return self.proc.returncode


class Lab:
    """Hosts in their own network namespaces on one bridge: ``hosts[i]`` gets 10.77.0.(i+1)."""

    def __init__(self, hosts: list[str], log_dir: Path, tag: str | None = None):
        self.tag = tag or str(os.getpid())
        self.log_dir = log_dir
        self.switch = f"drsw-{self.tag}"
        self.ns = {h: f"dr{h}-{self.tag}" for h in hosts}
        self.addr = {h: f"{SUBNET}.{i + 1}" for i, h in enumerate(hosts)}
        self.procs: list[Proc] = []
        self._made: list[str] = []

    def _ip(self, *args: str) -> None:
        r = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10)
        if r.returncode != 0:
            raise RuntimeError(f"ip {' '.join(args)}: {r.stderr.strip()}")

    def up(self) -> Lab:
        self._ip("netns", "add", self.switch)
        self._made.append(self.switch)
        self._ip("-n", self.switch, "link", "add", "br0", "type", "bridge")
        self._ip("-n", self.switch, "link", "set", "br0", "up")
        for i, (h, ns) in enumerate(self.ns.items()):
            self._ip("netns", "add", ns)
            self._made.append(ns)
            port = f"p{i}"  # the host's cable on the switch side
            self._ip("link", "add", port, "netns", self.switch, "type", "veth", "peer", "name", "eth0", "netns", ns)
            self._ip("-n", self.switch, "link", "set", port, "master", "br0", "up")
            self._ip("-n", ns, "addr", "add", f"{self.addr[h]}/24", "dev", "eth0")
            self._ip("-n", ns, "link", "set", "lo", "up")
            self._ip("-n", ns, "link", "set", "eth0", "up")
        return self

    def link(self, host: str, up: bool) -> None:
        """The host's network cable in (``up``) or out: ``ip link set eth0 down/up`` in its namespace."""
        self._ip("-n", self.ns[host], "link", "set", "eth0", "up" if up else "down")

    def spawn(self, host: str, name: str, argv: list[str]) -> Proc:
        """``python argv...`` inside ``host``'s namespace."""
        cmd = ["ip", "netns", "exec", self.ns[host], sys.executable, *argv]
        p = Proc(name, cmd, self.log_dir / f"{name}-{len(self.procs)}.log")
        self.procs.append(p)
        return p

    def deepracing(self, host: str, name: str, args: list[str]) -> Proc:
        """``deepracing ARGS`` in ``host``; with RUST_LOG set, Zenoh's own log too (the roles do not start it)."""
        if os.environ.get("RUST_LOG"):
            # and the roles' own log at INFO with milliseconds (the agent configures none), to line up with Zenoh's
            boot = (
                "import logging, sys, runpy, zenoh; zenoh.init_log_from_env_or('error'); sys.argv[0] = 'deepracing'; "
                "logging.basicConfig(level=logging.INFO, format='%(asctime)s.%(msecs)03d %(name)s %(levelname)s "
                "%(message)s', datefmt='%H:%M:%S'); "
            )
            return self.spawn(
                host, name, ["-c", boot + "runpy.run_module('launcher.main', run_name='__main__')", *args]
            )
        return self.spawn(host, name, ["-m", "launcher.main", *args])

    def close(self) -> None:
        for p in reversed(self.procs):
            if p.alive():
                p.stop(3.0)
        for ns in reversed(self._made):  # anything still running in our namespaces was started by us
            r = subprocess.run(["ip", "netns", "pids", ns], capture_output=True, text=True)
            for pid in r.stdout.split():
                with contextlib.suppress(ProcessLookupError, ValueError):
                    os.kill(int(pid), signal.SIGKILL)
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        self._made.clear()


ECHO = """
import socket, sys
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.bind((sys.argv[1], int(sys.argv[2])))
print("echo ready", flush=True)
while True:
    data, peer = s.recvfrom(64)
    s.sendto(data, peer)
"""

PING = """
import json, socket, sys, time
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.settimeout(1.0)
out = []
for i in range(int(sys.argv[3])):
    t0 = time.perf_counter_ns()
    s.sendto(b"x", (sys.argv[1], int(sys.argv[2])))
    try:
        s.recvfrom(64)
        out.append((time.perf_counter_ns() - t0) / 1e3)
    except TimeoutError:
        pass
    time.sleep(0.01)
print(json.dumps(out))
"""


def link_rtt_us(lab: Lab, target: str, sources: list[str], n: int = 50) -> dict[str, list[float]]:
    """UDP round trips (µs) from each source host to ``target`` across the bridge."""
    port = 7999
    echo = lab.spawn(target, "echo", ["-c", ECHO, lab.addr[target], str(port)])
    try:
        echo.wait_line("echo ready", 20)
        out = {}
        for src in sources:
            r = subprocess.run(
                ["ip", "netns", "exec", lab.ns[src], sys.executable, "-c", PING, lab.addr[target], str(port), str(n)],
                capture_output=True,
                text=True,
                timeout=30,
            )
            out[src] = json.loads(r.stdout.strip().splitlines()[-1])
        return out
    finally:
        echo.stop(1.0)


class ArpLog:
    """The ARP packets a host's ``eth0`` sent and received, logged by ``arpwatch`` in its namespace.

    Why: a link that comes back drops the first packets for a few ms (the switch side of the cable,
    here the bridge port, is not forwarding yet). When the first one is an ARP request, the kernel
    asks again only after ``retrans_time_ms`` (1 s by default), and every connect behind it waits
    that long, whatever the roles do. ``kernel_wait_s`` measures that wait, so that a test can bound
    the rest.
    """

    def __init__(self, lab: Lab, host: str, max_s: float = 300.0):
        self.path = lab.log_dir / f"arp-{host}.jsonl"
        self.proc = lab.spawn(host, f"arpwatch-{host}", ["-m", "tests.launcher.netns_helpers", "arpwatch", "--out", str(self.path), "--max-s", str(max_s)])  # fmt: skip
        self.proc.wait_line("arpwatch ready", 20)

    def records(self) -> list[dict]:
        with contextlib.suppress(OSError):
            return [json.loads(ln) for ln in self.path.read_text().splitlines() if ln.endswith("}")]
        return []

    def kernel_wait_s(self, peer: str, after_ns: int, before_ns: int) -> float:
        """Seconds from this host's first ARP request for ``peer`` in (after, before) to ``peer``'s first
        reply, when a second request went out before that reply (the first one was lost); else 0."""
        recs = [r for r in self.records() if after_ns < r["t"] < before_ns]
        asked = [r["t"] for r in recs if r["out"] and r["op"] == "req" and r["tpa"] == peer]
        answered = [r["t"] for r in recs if not r["out"] and r["op"] == "rep" and r["spa"] == peer]
        if not asked or not answered:
            return 0.0
        first, reply = asked[0], answered[0]
        return (reply - first) / 1e9 if any(first < t < reply for t in asked[1:]) else 0.0


# ---------------------------------------------------------------- programs run inside a namespace


def _arpwatch(args) -> int:
    """Each ARP packet on eth0, sent or received: one JSON line (monotonic ns: the same clock in every namespace)."""
    import ctypes
    import socket
    import struct

    # every protocol (a socket for ARP alone is never shown what the host sends), kernel-filtered to ARP:
    # ldh [12]; jeq #0x806 → accept, else drop
    sock = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(0x0003))
    code = ctypes.create_string_buffer(b"".join(struct.pack("HBBI", *i) for i in ((0x28, 0, 0, 12), (0x15, 0, 1, 0x806), (0x06, 0, 0, 0x40000), (0x06, 0, 0, 0))))  # fmt: skip
    sock.setsockopt(socket.SOL_SOCKET, 26, struct.pack("HL", 4, ctypes.addressof(code)))  # SO_ATTACH_FILTER
    sock.bind(("eth0", 0))
    sock.settimeout(0.2)
    out = _Out(args.out)
    print("arpwatch ready", flush=True)
    deadline = time.monotonic() + args.max_s
    while time.monotonic() < deadline:
        try:
            data, addr = sock.recvfrom(128)
        except TimeoutError:
            continue
        except OSError:  # the link is down (ENETDOWN): it comes back
            time.sleep(0.01)
            continue
        t = time.monotonic_ns()
        if len(data) < 42:
            continue
        op = struct.unpack("!H", data[20:22])[0]
        out(
            t=t,
            out=addr[2] == socket.PACKET_OUTGOING,
            op="req" if op == 1 else "rep",
            spa=socket.inet_ntoa(data[28:32]),
            tpa=socket.inet_ntoa(data[38:42]),
        )
    return 0


def _session(connect: str, pki: Path, cn: str | None, timeout_ms: int = 5000):
    import zenoh

    from protocol.zenoh_config import ZenohSettings, ZenohTls

    tls = ZenohTls(
        ca=pki / "ca.pem",
        cert=pki / f"{cn}.pem" if cn else None,
        key=pki / f"{cn}.key" if cn else None,
        mtls=cn is not None,
    )
    s = ZenohSettings(mode="client", connect=[connect], tls=tls, connect_timeout_ms=timeout_ms)
    return zenoh.open(zenoh.Config.from_json5(s.to_json5()))


class _Out:
    def __init__(self, path: Path):
        self._f = open(path, "a", buffering=1)  # noqa: SIM115 - line-buffered for the test to tail
        self._lock = threading.Lock()

    def __call__(self, **rec) -> None:
        with self._lock:
            self._f.write(json.dumps(rec) + "\n")


def _monitor(args) -> int:
    from protocol import keys
    from protocol.messages import Command, Prediction, Telemetry

    out = _Out(args.out)
    session = _session(args.connect, args.pki, args.cn)
    car = args.car

    def on_cmd(s) -> None:
        t = time.monotonic_ns()
        c = Command.from_bytes(s.payload.to_bytes())
        out(
            k="cmd",
            t=t,
            seq=c.sequence,
            safe=c.safe,
            steer=c.steer,
            throttle=c.throttle,
            brake=c.brake,
            cap=c.capture_time_ns,
            pub=c.publish_time_ns,
            fid=c.source_frame_id,
            reason=c.reason,
        )

    def on_pred(s) -> None:
        p = Prediction.from_bytes(s.payload.to_bytes())
        tm = p.timing
        out(
            k="pred",
            t=time.monotonic_ns(),
            fid=p.frame_id,
            cap=p.capture_time_ns,
            model=p.model_id,
            transport_ms=tm.transport_ms,
            queue_ms=tm.queue_ms,
            model_ms=tm.model_ms,
        )

    def on_tel(s) -> None:
        m = Telemetry.from_bytes(s.payload.to_bytes())
        out(k="tel", t=time.monotonic_ns(), x=m.position.x, z=m.position.z, speed=m.speed)

    def on_foreign(s) -> None:
        out(k="foreign", t=time.monotonic_ns(), key=str(s.key_expr))

    def on_alive(s) -> None:
        out(k="alive", t=time.monotonic_ns(), key=str(s.key_expr), kind=str(s.kind))

    subs = [
        session.declare_subscriber(keys.command(car), on_cmd),
        session.declare_subscriber(keys.prediction(car), on_pred),
        session.declare_subscriber(keys.telemetry(car), on_tel),
        session.liveliness().declare_subscriber(f"{keys.ROOT}/{keys.ALIVE}/**", on_alive, history=True),
    ]
    for other in args.watch_cars:
        subs.append(session.declare_subscriber(f"{keys.ROOT}/{other}/**", on_foreign))
    out(k="ready", t=time.monotonic_ns())
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    queried = False
    deadline = time.monotonic() + args.max_s
    while not stop.wait(0.2) and time.monotonic() < deadline:
        if (
            not queried
            and args.token
            and any(
                str(r.ok.key_expr) == keys.alive("server", args.server)
                for r in session.liveliness().get(keys.alive("server", args.server), timeout=0.5)
                if r.ok
            )
        ):
            queried = True
            for label, params in (("none", ""), ("wrong", "token=wrong"), ("right", f"token={args.token}")):
                sel = keys.predict_query(car) + (f"?{params}" if params else "")
                replies = [_reply(r) for r in session.get(sel, timeout=3.0)]
                out(k="query", t=time.monotonic_ns(), token=label, replies=replies)
    for s in subs:
        with contextlib.suppress(Exception):
            s.undeclare()
    session.close()
    return 0


def _reply(r) -> dict:
    if r.ok is not None:
        return {"ok": r.ok.payload.to_bytes().decode(errors="replace")[:200]}
    return {"err": r.err.payload.to_bytes().decode(errors="replace")[:200]}


def _rogue(args) -> int:
    """Every attack of issue 14, each counted; the test checks on the real hosts that none arrived."""
    import numpy as np

    from protocol import keys
    from protocol.frame_codec import encode_frame
    from protocol.messages import Command, FrameMeta, Prediction

    cn = None if args.cn == "none" else args.cn
    report: dict = {"cn": args.cn}
    try:
        session = _session(args.connect, args.pki, cn, timeout_ms=3000)
    except Exception as exc:
        report["open"] = f"refused: {exc}"
        # and without TLS at all, on the router's port: it speaks TLS only
        try:
            import zenoh

            from protocol.zenoh_config import ZenohSettings

            plain = args.connect.replace("tls/", "tcp/", 1)
            s = ZenohSettings(mode="client", connect=[plain], connect_timeout_ms=3000)
            zenoh.open(zenoh.Config.from_json5(s.to_json5())).close()
            report["open_plain_tcp"] = "ok"
        except Exception as exc2:
            report["open_plain_tcp"] = f"refused: {exc2}"
        args.out.write_text(json.dumps(report))
        return 0
    report["open"] = "ok"
    car, fake = args.car, args.fake_car
    got: dict[str, int] = {"command": 0, "prediction": 0, "telemetry": 0, "frame": 0}
    lock = threading.Lock()

    def counter(name):
        def on(_s) -> None:
            with lock:
                got[name] += 1

        return on

    import zenoh

    remote = zenoh.Locality.REMOTE  # a session's own subscriber would see its own puts
    subs = [
        session.declare_subscriber(keys.command(car), counter("command"), allowed_origin=remote),
        session.declare_subscriber(keys.prediction(car), counter("prediction"), allowed_origin=remote),
        session.declare_subscriber(keys.telemetry(car), counter("telemetry"), allowed_origin=remote),
        session.declare_subscriber(keys.frame(car), counter("frame"), allowed_origin=remote),
    ]
    token = session.liveliness().declare_token(keys.alive("server", f"rogue{os.getpid()}"))
    cmd_pub = session.declare_publisher(keys.command(car))
    pred_pub = session.declare_publisher(keys.prediction(car))
    frame_pub = session.declare_publisher(keys.frame(fake))
    img = np.full((66, 200, 3), 77, np.uint8)
    sent = {"command": 0, "prediction": 0, "frame": 0}
    t_end = time.monotonic() + args.seconds
    i = 0
    while time.monotonic() < t_end:
        now = time.monotonic_ns()
        cmd_pub.put(
            Command(
                car_id=car, sequence=10**9 + i, steer=ROGUE_STEER, throttle=1.0, brake=0.0, capture_time_ns=now,
                source_frame_id=10**9 + i, reason="rogue", publish_time_ns=now,
            ).to_bytes()
        )  # fmt: skip
        pred_pub.put(
            Prediction(
                car_id=car, frame_id=10**9 + i, capture_time_ns=now, control_points=[(0.0, 0.0), (5.0, 20.0),
                (10.0, 40.0), (15.0, 60.0)], order=3, horizon_s=2.0, model_id=ROGUE_MODEL, publish_time_ns=now,
            ).to_bytes()
        )  # fmt: skip
        frame_pub.put(encode_frame(FrameMeta(car_id=fake, frame_id=i, capture_time_ns=now, width=200, height=66), img))
        sent["command"] += 1
        sent["prediction"] += 1
        sent["frame"] += 1
        i += 1
        time.sleep(1 / 60)
    report["sent"] = sent
    # the predict queryable without a token (and with a guessed one)
    report["query_no_token"] = [_reply(r) for r in session.get(keys.predict_query(car), timeout=2.0)]
    report["query_guess"] = [_reply(r) for r in session.get(keys.predict_query(car) + "?token=x", timeout=2.0)]
    report["alive_servers_seen"] = [  # its own token is among them: a session sees its own declarations
        str(r.ok.key_expr) for r in session.liveliness().get(keys.alive_pattern("server"), timeout=1.0) if r.ok
    ]
    with lock:
        report["received"] = dict(got)
    token.undeclare()
    for s in subs:
        s.undeclare()
    session.close()
    args.out.write_text(json.dumps(report))
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="netns_helpers", description="programs the multi-host test runs in a namespace")
    sub = p.add_subparsers(dest="what", required=True)
    for name in ("monitor", "rogue"):
        q = sub.add_parser(name)
        q.add_argument("--connect", required=True, help="the router's tls/ endpoint")
        q.add_argument("--pki", type=Path, required=True, help="folder of deepracing certs")
        q.add_argument("--cn", required=True, help="certificate common name (rogue: 'none' = no certificate)")
        q.add_argument("--car", default="A", help="the real car")
        q.add_argument("--out", type=Path, required=True, help="JSON lines (monitor) or one JSON report (rogue)")
    m = sub.choices["monitor"]
    m.add_argument("--watch-cars", nargs="*", default=[], help="cars whose every key is logged as foreign")
    m.add_argument("--token", default="", help="the server's token, for the predict query checks")
    m.add_argument("--server", default="gpu0", help="the server's name")
    m.add_argument("--max-s", type=float, default=300.0, help="stop after this long")
    r = sub.choices["rogue"]
    r.add_argument("--fake-car", default="Z", help="a car that does not exist")
    r.add_argument("--seconds", type=float, default=2.0, help="how long to publish")
    a = sub.add_parser("arpwatch")
    a.add_argument("--out", type=Path, required=True, help="JSON lines, one per ARP packet")
    a.add_argument("--max-s", type=float, default=300.0, help="stop after this long")
    args = p.parse_args(argv)
    return {"monitor": _monitor, "rogue": _rogue, "arpwatch": _arpwatch}[args.what](args)


if __name__ == "__main__":
    sys.exit(main())
