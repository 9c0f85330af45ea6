"""The deployment across hosts: each role in its own network namespace, mutual TLS and the fleet ACL on.

Hosts on one bridge (10.77.0.0/24, namespaces made and removed here; skipped where they cannot be
made): router .1 (``deepracing router --cars A B --servers gpu0 --observers monitor``), game .2
(``deepracing sim`` + ``deepracing agent``), gpu .3 (``deepracing server`` with a token), controller
.4, rogue .5, monitor .6 (an observer: the test's eyes on the bus). Every role is a client of the
router over ``tls/10.77.0.1:7448`` with its own certificate from ``deepracing certs``. The
simulator's joystick block is shared memory, so this process reads what the agent applied (write
time, values) on the same monotonic clock as every message's stamps.

One fleet for the module: the loop drives while rogues (no certificate; car B's controller and
agent certificates) try every attack of issue 14; the server's cable is pulled for 3 s, then the
controller's, then the game host's; then the server is killed and restarted. Printed: link RTT, frame → command applied
p50/p99, each restore → first fresh command applied (and how much of it the kernel spent asking
again for the router's address: netns_helpers.ArpLog), and each attack's result. With RUST_LOG set,
the roles also write Zenoh's own log (netns_helpers.Lab.deepracing).
"""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("zenoh")
pytest.importorskip("cryptography")

from tests.launcher.netns_helpers import (
    ROGUE_MODEL,
    ROGUE_STEER,
    ArpLog,
    Lab,
    link_rtt_us,
    namespaces_unavailable,
)

HOSTS = ["router", "game", "gpu", "ctl", "rogue", "mon"]
CAR = "A"
TOKEN = "netns-test-token"
MAX_AGE_MS = 500.0  # the agent's --command-max-age-ms default
SAFE = (0.0, 0.0, 0.5)
CUT_S = 3.0
# The controller's prediction age limit here. Its default (100 ms) is for a GPU box; on a loaded,
# shared 2-core CPU box the model alone takes 25-50 ms a frame, predictions arrive 60-200 ms after
# their frame, and with 100 ms the car sat braked for seconds at a time, which would time the CPU,
# not the network. The agent's own limit (500 ms, its default) still guards what is applied.
STALE_MS = "250"
# Issue 14's target: driving within 0.5 s of a restored link; the bound leaves a loaded, shared 2-core box
# room. Every role renews its Zenoh session on a lost link (protocol/session_renewal.py): server link
# 0.18-0.31 s (before, on Zenoh's own reconnect: 0.11-0.68 s; 1.6 s with its default 10 s lease), controller
# 0.06-0.30 s, game host 0.15-0.49 s (before: 0.63-1.30 s in 5 of 11 runs, and 1.00-1.04 s in 3 of 3:
# Zenoh's reconnect joined the router's dying session). Not ours, and not counted: the kernel's wait when
# the link's first ARP request is lost (sent in the first few ms of the link coming up, before the switch
# port forwards), 1.0 s until it asks again (retrans_time_ms), with every connect queued behind it (likely the
# game host's 1.90 s once; 1.16-1.34 s in 3 of 53 cuts timed to hit that window; netns_helpers.ArpLog).
RECOVERY_TARGET_S, LINK_BOUND_S = 0.5, 1.0


class JoyLog:
    """Every write into the simulator's joystick block: (write_ns, sequence, steer, throttle, brake)."""

    def __init__(self, instance: str, max_s: float = 240.0):
        self.instance, self.max_s = instance, max_s
        self.writes: list[tuple[int, int, float, float, float]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        from protocol.shm import VirtualJoystick

        t_end = time.monotonic() + self.max_s
        joy = None
        while joy is None and not self._stop.is_set() and time.monotonic() < t_end:
            try:
                joy = VirtualJoystick(self.instance)
            except (FileNotFoundError, ValueError):
                time.sleep(0.05)
        last = None
        while joy is not None and not self._stop.is_set() and time.monotonic() < t_end:
            try:
                st = joy.read()
            except TimeoutError:
                continue
            if st.write_time_ns != last:
                last = st.write_time_ns
                self.writes.append((st.write_time_ns, st.sequence, st.steer, st.throttle, st.brake))
            time.sleep(0.001)  # write times are the agent's own stamps: polling only finds them
        if joy is not None:
            joy.close()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)


class JsonLines:
    """A JSON-lines file another process appends to, read incrementally (whole lines only)."""

    def __init__(self, path: Path):
        self.path, self.records, self._pos = path, [], 0

    def __call__(self) -> list[dict]:
        if self.path.exists():
            with open(self.path, "rb") as f:
                f.seek(self._pos)
                chunk = f.read()
            end = chunk.rfind(b"\n") + 1
            self._pos += end
            self.records.extend(json.loads(ln) for ln in chunk[:end].splitlines() if ln.strip())
        return self.records


def _wait(pred, timeout_s: float, what: str, *procs) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return
        for p in procs:
            assert p.alive(), f"{p.name} exited while waiting for {what}\n{p.tail()}"
        time.sleep(0.05)
    raise AssertionError(f"no {what} within {timeout_s} s\n" + "\n".join(p.tail() for p in procs))


def _applied(writes, cmds) -> list[tuple[int, dict]]:
    """The joystick writes that applied a (non-safe) command, each with the command it applied.

    A command's write steps the joystick's sequence (the deadman's does not); the command is the
    latest one published before the write with exactly its values (the agent's calibration is the
    identity by default)."""
    live = sorted((c for c in cmds if not c["safe"]), key=lambda c: c["pub"])
    pubs = np.array([c["pub"] for c in live], dtype=np.int64)
    out = []
    prev_seq = None
    for w_ns, seq, steer, thr, brk in writes:
        stepped = prev_seq is not None and seq != prev_seq
        prev_seq = seq
        if not stepped or (steer, thr, brk) == SAFE:
            continue
        i = int(np.searchsorted(pubs, w_ns, side="right")) - 1
        while i >= 0 and w_ns - live[i]["pub"] < 2_000_000_000:
            c = live[i]
            if (c["steer"], c["throttle"], c["brake"]) == (steer, thr, brk):
                out.append((w_ns, c))
                break
            i -= 1
    return out


def _pct(values, q) -> float:
    return float(np.percentile(np.asarray(values), q)) if len(values) else math.nan


def _path_m(tel: list[dict]) -> float:
    xs = np.array([[t["x"], t["z"]] for t in tel])
    return float(np.linalg.norm(np.diff(xs, axis=0), axis=1).sum()) if len(xs) > 1 else 0.0


def _tls(pki: Path, cn: str) -> list[str]:
    return ["--zenoh-ca", str(pki / "ca.pem"), "--zenoh-cert", str(pki / f"{cn}.pem"), "--zenoh-key", str(pki / f"{cn}.key"), "--zenoh-mtls"]  # fmt: skip


def _cut(lab: Lab, host: str, seconds: float) -> tuple[int, int, int]:
    """(cut, restore asked, restored) monotonic ns: no packet leaves the host between the first two."""
    t_down = time.monotonic_ns()
    lab.link(host, up=False)
    time.sleep(seconds)
    t_restore = time.monotonic_ns()
    lab.link(host, up=True)
    return t_down, t_restore, time.monotonic_ns()


@dataclass
class Fleet:
    lab: Lab
    tmp: Path
    pki: Path
    ep: str
    joy: JoyLog
    mon: JsonLines
    server_args: list[str]
    procs: dict[str, object] = field(default_factory=dict)
    t_ready: int = 0

    def alive(self, key: str, after: int = 0, gone: bool = False) -> list[dict]:
        return [
            r
            for r in self.mon()
            if r["k"] == "alive" and r["key"] == key and r["t"] > after and ("DELETE" in r["kind"]) == gone
        ]

    def cmds(self) -> list[dict]:
        return [r for r in self.mon() if r["k"] == "cmd"]

    def applied(self, after: int = 0) -> list[tuple[int, dict]]:
        return [(w, c) for w, c in _applied(self.joy.writes, self.cmds()) if w > after]

    def running(self) -> list:
        return [p for p in self.procs.values() if p.alive() or p.name != "server"]


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    """The five hosts (and the monitor) up, every role a client of the router over mutual TLS, driving."""
    reason = namespaces_unavailable()
    if reason:
        pytest.skip(reason)
    from inference_server.config import default_checkpoint
    from inference_server.models.base import read_metadata
    from protocol import keys

    tmp = tmp_path_factory.mktemp("netns")
    (tmp / "logs").mkdir()
    lab = Lab(HOSTS, tmp / "logs")
    joy = None
    try:
        lab.up()
        ckpt = default_checkpoint()
        meta = read_metadata(ckpt)
        size = f"{meta.image_width}x{meta.image_height}"  # the simulator renders at the model's size natively
        pki = tmp / "pki"
        names = [f"router={lab.addr['router']}", "server-gpu0", f"agent-{CAR}", f"controller-{CAR}"]
        names += ["agent-B", "controller-B", "monitor"]
        cmd = [sys.executable, "-m", "launcher.main", "certs", str(pki), *names]
        made = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
        assert made.returncode == 0, made.stderr
        ep = f"tls/{lab.addr['router']}:7448"
        client = ["--mode", "client", "--connect", ep]
        inst = f"netns{uuid.uuid4().hex[:10]}"
        procs: dict = {}
        procs["router"] = lab.deepracing("router", "router", ["router", "--listen", ep, *_tls(pki, "router"), "--cars", CAR, "B", "--servers", "gpu0", "--observers", "monitor"])  # fmt: skip
        procs["router"].wait_line("access control on", 30)
        mon_log = tmp / "monitor.jsonl"
        procs["monitor"] = lab.spawn("mon", "monitor", ["-m", "tests.launcher.netns_helpers", "monitor", "--connect", ep, "--pki", str(pki), "--cn", "monitor", "--car", CAR, "--out", str(mon_log), "--watch-cars", "Z", "B", "--token", TOKEN, "--max-s", "300"])  # fmt: skip
        server_args = ["server", "--checkpoint", str(ckpt), "--name", "gpu0", "--no-http", "--token", TOKEN, "--accel", "eager", "--threads", "1", "--warmup-iters", "1", "--status-interval", "0", *client, *_tls(pki, "server-gpu0")]  # fmt: skip
        procs["server"] = lab.deepracing("gpu", "server", server_args)
        procs["controller"] = lab.deepracing("ctl", "controller", ["controller", "--car", CAR, "--stale-ms", STALE_MS, "--status-interval", "0", *client, *_tls(pki, f"controller-{CAR}")])  # fmt: skip
        procs["sim"] = lab.deepracing("game", "sim", ["sim", "--driver", "joystick", "--screen", inst, "--screen-size", size, "--joystick", inst, "--udp", "127.0.0.1:20777", "--laps", "30", "--max-time", "900", "--no-progress"])  # fmt: skip
        joy = JoyLog(inst, max_s=300)
        _wait(lambda: Path(f"/dev/shm/deepracing-joystick-{inst}").exists(), 60, "the joystick", procs["sim"])
        procs["agent"] = lab.deepracing("game", "agent", ["agent", "--car", CAR, "--frame-source", f"sim:{inst}", "--frame-size", size, "--udp-host", "127.0.0.1", "--udp-port", "20777", "--joystick", f"sim:{inst}", "--status-interval", "0", *client, *_tls(pki, f"agent-{CAR}")])  # fmt: skip
        f = Fleet(lab, tmp, pki, ep, joy, JsonLines(mon_log), server_args, procs)
        for role, name in (("server", "gpu0"), ("agent", CAR), ("controller", CAR)):
            key = keys.alive(role, name)
            _wait(lambda k=key: f.alive(k), 120, f"alive/{role}/{name}", *procs.values())
        f.t_ready = time.monotonic_ns()
        _wait(lambda: len(f.applied()) >= 60, 60, "driving", *procs.values())
        yield f
    finally:
        if joy is not None:
            joy.close()
        agent = lab.procs and next((p for p in lab.procs if p.name == "agent"), None)
        lab.close()
        if agent is not None:
            final = [ln for ln in agent.text().splitlines() if ln.startswith("final: ")]
            print(f"\nagent {final[-1] if final else '(no final status)'}")


def test_the_loop_drives_across_namespaces_and_every_attack_is_refused(fleet):
    from protocol import keys

    f = fleet
    rtt = link_rtt_us(f.lab, "router", ["game", "gpu", "ctl"])
    t_attack = time.monotonic_ns()
    rogues = {}
    for cn in ("none", "controller-B", "agent-B"):
        out = f.tmp / f"rogue-{cn}.json"
        p = f.lab.spawn("rogue", f"rogue-{cn}", ["-m", "tests.launcher.netns_helpers", "rogue", "--connect", f.ep, "--pki", str(f.pki), "--cn", cn, "--car", CAR, "--fake-car", "Z", "--out", str(out), "--seconds", "3"])  # fmt: skip
        rogues[cn] = (p, out)
    for p, _out in rogues.values():
        p.proc.wait(60)
    t_attack_end = time.monotonic_ns()
    time.sleep(1.0)
    t_end = time.monotonic_ns()

    records = f.mon()
    cmds = f.cmds()
    drive = [(w, c) for w, c in f.applied(f.t_ready) if w < t_end]
    lat = [(w - c["cap"]) / 1e6 for w, c in drive]
    tel = [r for r in records if r["k"] == "tel" and f.t_ready <= r["t"] < t_end]
    dist = _path_m(tel)
    preds = [r for r in records if r["k"] == "pred" and f.t_ready <= r["t"] < t_end]
    stage = {
        s: _pct([r[s] for r in preds if r.get(s) is not None], 50) for s in ("transport_ms", "queue_ms", "model_ms")
    }
    rtts = {h: (_pct(v, 50), _pct(v, 99)) for h, v in rtt.items()}
    before = sum(1 for w, _c in drive if w < t_attack) / ((t_attack - f.t_ready) / 1e9)
    during = sum(1 for w, _c in drive if t_attack <= w < t_attack_end) / ((t_attack_end - t_attack) / 1e9)
    reports = {cn: json.loads(out.read_text()) for cn, (_p, out) in rogues.items()}
    print(
        "\nlink RTT (UDP, to the router) µs p50/p99: "
        + ", ".join(f"{h} {a:.0f}/{b:.0f}" for h, (a, b) in rtts.items())
        + f"\nframe → command applied over mTLS via the router: p50 {_pct(lat, 50):.1f} ms, p99 {_pct(lat, 99):.1f} ms "
        f"({len(lat)} commands; server p50 transport {stage['transport_ms']:.1f} ms, queue {stage['queue_ms']:.1f} ms, "
        f"model {stage['model_ms']:.1f} ms); the car drove {dist:.0f} m in {(t_end - f.t_ready) / 1e9:.1f} s"
        f"\ncommands applied per second: {before:.1f} before the attacks, {during:.1f} during them"
    )
    for cn, rep in reports.items():
        print(f"rogue {cn}: {json.dumps(rep)}")

    # the loop drove, across the namespaces
    assert len(lat) >= 100, len(lat)
    assert dist > 2.0, dist  # it starts at rest: held by the brake (safe commands, deadman) it would not move
    # every attack refused
    assert reports["none"]["open"].startswith("refused"), reports["none"]
    assert reports["none"]["open_plain_tcp"].startswith("refused"), reports["none"]
    for cn in ("controller-B", "agent-B"):
        rep = reports[cn]
        assert rep["open"] == "ok", rep  # a real certificate of the fleet: let in, and then refused each time
        assert rep["sent"]["command"] > 50 and rep["sent"]["prediction"] > 50 and rep["sent"]["frame"] > 50, rep
        assert rep["received"] == {"command": 0, "prediction": 0, "telemetry": 0, "frame": 0}, rep
        assert not any("ok" in r for r in rep["query_no_token"] + rep["query_guess"]), rep
    assert not [c for c in cmds if c["reason"] == "rogue" or c["steer"] == ROGUE_STEER]
    assert not [w for w in f.joy.writes if w[2] == ROGUE_STEER], "a rogue's command reached the joystick"
    assert not [r for r in records if r["k"] == "pred" and r["model"] == ROGUE_MODEL]
    assert not [r for r in records if r["k"] == "foreign"], [r for r in records if r["k"] == "foreign"][:5]
    servers = {r["key"] for r in records if r["k"] == "alive" and "/alive/server/" in r["key"]}
    assert servers == {keys.alive("server", "gpu0")}, servers
    queries = {r["token"]: r["replies"] for r in records if r["k"] == "query"}
    assert queries, "the monitor never queried the server"
    for label in ("none", "wrong"):
        assert queries[label] and all("unauthorized" in r.get("err", "") for r in queries[label]), queries
    assert queries["right"] and not any("unauthorized" in r.get("err", "") for r in queries["right"]), queries
    # the real car's stream unaffected: every command applied during the attacks is one the real
    # controller sent (matched to the monitor's, where no rogue command ever appears); the rate may
    # dip only because three more processes share the same two cores (0.5-1.07 x measured)
    assert during > 0.3 * before, (before, during)


def test_driving_resumes_after_each_link_returns(fleet):
    f = fleet
    hosts = {"gpu": "server", "ctl": "controller", "game": "game host"}
    arp = {h: ArpLog(f.lab, h, max_s=120) for h in hosts}
    cuts = {}
    for h, what in hosts.items():
        cuts[h] = _cut(f.lab, h, CUT_S)
        _wait(lambda t=cuts[h][2]: f.applied(t), 30, f"driving after the {what}'s link", *f.running())
        time.sleep(1.0 if h != "game" else 0.5)
    cmds, applied = f.cmds(), f.applied(f.t_ready)

    def recovery(host: str) -> tuple[float, float, float]:
        """(link restored → first fresh command applied, s; of which the kernel's wait for a lost ARP
        request, s; link cut → car held safe, ms)."""
        t_down, t_restore, t_up = cuts[host]
        safe_at = [r["t"] for r in cmds if r["t"] > t_down and r["safe"]][:1]
        held = [w[0] for w in f.joy.writes if w[0] > t_down and (w[2], w[3], w[4]) == SAFE][:1]
        first = next(w for w, _c in applied if w > t_up)
        kernel = arp[host].kernel_wait_s(f.lab.addr["router"], t_restore, first)
        safe = (min(safe_at + held) - t_down) / 1e6 if safe_at + held else math.nan
        return (first - t_up) / 1e9, kernel, safe

    rec = {h: recovery(h) for h in hosts}
    ages_ms = [(w - c["cap"]) / 1e6 for w, c in applied]
    lines = []
    for h, what in hosts.items():
        r, kernel, safe = rec[h]
        lost = f" ({kernel:.3f} s of it the kernel's wait for a lost ARP request)" if kernel else ""
        lines.append(
            f"{what} link cut {CUT_S:.0f} s: safe after {safe:.0f} ms, first fresh command applied {r:.3f} s "
            f"after the link came back{lost} (target {RECOVERY_TARGET_S} s)"
        )
    print(
        "\n" + "\n".join(lines) + f"\n{len(applied)} commands applied so far, the oldest {max(ages_ms):.0f} ms after "
        f"its frame (limit {MAX_AGE_MS:.0f})"
    )
    stale = [a for a in ages_ms if a > MAX_AGE_MS + 10.0]
    assert not stale, f"commands applied older than {MAX_AGE_MS} ms: {stale[:10]}"
    assert max(safe for _r, _k, safe in rec.values()) < 1000, rec
    # ours: everything but the kernel's ARP retry, on every link (a lost first ARP costs any host the same)
    assert all(r - kernel < LINK_BOUND_S for r, kernel, _s in rec.values()), rec
    assert all(kernel < 1.5 for _r, kernel, _s in rec.values()), rec  # one retry (retrans_time_ms 1000), no more


def test_a_killed_server_is_replaced_by_a_restarted_one(fleet):
    from protocol import keys

    f = fleet
    t_kill = time.monotonic_ns()
    f.procs["server"].signal(signal.SIGKILL)
    f.procs["server"].proc.wait(10)
    f.procs["server2"] = f.lab.deepracing("gpu", "server2", f.server_args)
    key = keys.alive("server", "gpu0")
    _wait(lambda: f.alive(key, t_kill, gone=True), 30, "the killed server's token gone", *f.running())
    t_gone = f.alive(key, t_kill, gone=True)[0]["t"]
    _wait(lambda: f.alive(key, t_kill), 120, "the restarted server's token", *f.running())
    t_back = f.alive(key, t_kill)[0]["t"]
    _wait(lambda: f.applied(t_back), 30, "driving with the restarted server", *f.running())
    first = f.applied(t_back)[0][0]
    held = [c for c in f.cmds() if t_kill < c["t"] < t_back and not c["safe"]]
    safe = [
        c for c in f.cmds() if t_gone + 100_000_000 < c["t"] < t_back
    ]  # (a command in flight at the token's end may still be live)
    print(
        f"\nserver killed: its token gone {(t_gone - t_kill) / 1e6:.0f} ms later; restarted: first command applied "
        f"{(first - t_back) / 1e9:.3f} s after its token ({(t_back - t_kill) / 1e9:.1f} s to start)"
    )
    assert safe and all(c["safe"] for c in safe), "commands while no server was alive must be safe"
    assert len(held) <= 30, len(held)  # the last predictions, until they go stale
    assert (first - t_back) / 1e9 < 10.0
