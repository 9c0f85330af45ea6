"""Several servers sharing cars: the rendezvous assignment as pure functions, then two real
`deepracing server` processes behind a Zenoh router in this process, four cars, one server killed."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from inference_server.sharding import Shard, assign, owner, weight

ROOT = Path(__file__).resolve().parents[2]
names = st.text(alphabet="abcdefghijklmnopqrstuvwxyz0123456789_-", min_size=1, max_size=12)


# ------------------------------------------------------------------ the assignment
def _shard(me: str, live) -> Shard:
    """Server ``me``'s view after hearing of ``live`` (its own name among them is ignored) and joining."""
    sh = Shard(me)
    for s in live:
        sh.server_up(s)
    sh.join()
    return sh


@given(cars=st.lists(names, min_size=1, max_size=30, unique=True), servers=st.sets(names, min_size=1, max_size=8))
def test_every_car_has_exactly_one_owner_the_highest_weight(cars, servers):
    got = assign(cars, servers)
    for car in cars:
        # independently: the server whose weight is the maximum (a brute-force argmax over the pairs)
        weights = {s: weight(car, s) for s in servers}
        assert got[car] == max(weights, key=lambda s: (weights[s], s))
        # and each server, asking only "is it me?", agrees: exactly one says yes
        assert sum(_shard(s, servers).owns(car) for s in servers) == 1


@given(cars=st.lists(names, min_size=1, max_size=30, unique=True), servers=st.sets(names, min_size=2, max_size=8))
def test_removing_a_server_moves_only_its_cars_and_adding_it_back_restores_them(cars, servers):
    before = assign(cars, servers)
    gone = sorted(servers)[0]
    after = assign(cars, servers - {gone})
    for car in cars:
        if before[car] != gone:
            assert after[car] == before[car]  # nobody else's car moves
        else:
            assert after[car] != gone and after[car] in servers
    assert assign(cars, servers) == before  # order-free and deterministic


def test_the_hash_is_stable_across_processes():
    # Python's hash() is salted per process; BLAKE2b is not: the value another process computes
    code = "from inference_server.sharding import weight; print(weight('car0', 'sa'))"
    other = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert int(other.stdout) == weight("car0", "sa")
    assert owner("car0", []) is None


def test_a_shard_owns_nothing_until_it_joins_and_all_owns_everything():
    s = Shard("sa")
    assert not s.owns("car0")
    s.join()
    assert s.owns("car0") and s.live() == ["sa"]
    s.server_up("sb")
    assert [c for c in ("car0", "car1", "car2", "car3") if s.owns(c)] == ["car0", "car1"]  # assign() below
    s.server_down("sb")
    assert all(s.owns(c) for c in ("car0", "car1", "car2", "car3"))
    s.leave()
    assert not s.owns("car0")
    assert Shard("sa", "all").owns("anything")
    with pytest.raises(ValueError, match="shard mode"):
        Shard("sa", "some")


# ------------------------------------------------------------------ two real servers
CARS = ["car0", "car1", "car2", "car3"]
SERVERS = ["sa", "sb"]


def _start_server(name: str, ckpt: Path, router_port: int) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "launcher.main", "server", "--checkpoint", str(ckpt), "--name", name]
    cmd += ["--connect", f"tcp/127.0.0.1:{router_port}", "--no-http", "--status-interval", "0"]
    cmd += ["--accel", "eager", "--threads", "1", "--warmup-iters", "1", "--shard", "auto"]
    return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


@pytest.fixture
def fleet(tmp_path):
    """A router session in this process, two servers (each running a model whose model_id names it)."""
    import zenoh

    from inference_server.models.base import save_checkpoint
    from protocol.zenoh_config import ZenohSettings
    from tests.inference_server.serving_helpers import small_model
    from tests.net_helpers import free_port

    port = free_port()
    router = zenoh.open(
        zenoh.Config.from_json5(ZenohSettings(mode="router", listen=[f"tcp/127.0.0.1:{port}"]).to_json5())
    )
    procs = {}
    for name in SERVERS:
        ckpt = tmp_path / f"{name}.pt"
        save_checkpoint(ckpt, small_model("bezier", model_id=f"from-{name}"))
        procs[name] = _start_server(name, ckpt, port)

    def restart(name: str) -> None:
        procs[name] = _start_server(name, tmp_path / f"{name}.pt", port)

    yield router, procs, restart
    for p in procs.values():
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    for p in procs.values():
        try:
            p.wait(timeout=15)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
    router.close()


def _alive(router) -> set[str]:
    from protocol import keys

    return {str(r.ok.key_expr).rsplit("/", 1)[-1] for r in router.liveliness().get(keys.alive_pattern("server"))}


def test_two_servers_split_four_cars_and_the_survivor_takes_over_a_killed_ones(fleet):
    from inference_server.window import encode_window
    from protocol import keys
    from protocol.messages import FrameMeta, Prediction
    from tests.inference_server.serving_helpers import frame_bytes

    router, procs, restart = fleet
    expect = assign(CARS, SERVERS)
    assert sorted(expect.values()) == ["sa", "sa", "sb", "sb"]  # computed here; the servers must agree
    deadline = time.monotonic() + 240  # two model loads on a loaded 2-core box
    while _alive(router) != set(SERVERS):
        for name, p in procs.items():
            assert p.poll() is None, f"server {name} exited: {p.stdout.read()}"
        assert time.monotonic() < deadline, "servers not ready"
        time.sleep(0.3)
    time.sleep(1.0)  # each has heard of the other

    lock = threading.RLock()
    got: dict[str, list[tuple[int, str]]] = {c: [] for c in CARS}  # (received ns, server)

    def on_pred(sample) -> None:
        p = Prediction.from_bytes(sample.payload.to_bytes())
        with lock:
            got[p.car_id].append((time.monotonic_ns(), p.model_id.removeprefix("from-")))

    sub = router.declare_subscriber(keys.all_cars("prediction"), on_pred)
    pubs = {c: router.declare_publisher(keys.frame(c)) for c in CARS}
    frame_id = 0

    def publish_until(cond, timeout_s: float) -> bool:
        nonlocal frame_id
        end = time.monotonic() + timeout_s
        while time.monotonic() < end and frame_id < 20_000:
            for car, pub in pubs.items():
                pub.put(frame_bytes(car, frame_id)[0])
            frame_id += 1
            if cond():
                return True
            time.sleep(0.02)  # 50 Hz per car
        return cond()

    def count(car: str, server: str, since_ns: int = 0) -> int:
        with lock:
            return sum(1 for t, s in got[car] if s == server and t >= since_ns)

    assert publish_until(lambda: all(count(c, expect[c]) >= 10 for c in CARS), 60), got
    with lock:
        served_by = {c: {s for _, s in rows} for c, rows in got.items()}
    assert served_by == {c: {expect[c]} for c in CARS}  # exactly one server per car, the hash's
    print(
        f"\nsharding: {', '.join(f'{c}→{expect[c]}' for c in CARS)}; predictions per car {[len(got[c]) for c in CARS]}"
    )

    # a predict query for a car reaches both servers; only its owner answers
    c = 5  # the bezier configuration's context length
    frames = [
        (FrameMeta(car_id="car2", frame_id=i, capture_time_ns=i, width=200, height=66), frame_bytes("car2", i)[1])
        for i in range(c)
    ]
    replies = list(router.get(keys.predict_query("car2"), payload=encode_window(frames), timeout=10.0))
    assert [json.loads(r.ok.payload.to_bytes())["model_id"] for r in replies] == [f"from-{expect['car2']}"]

    # kill sa hard: its link closes, the router drops its token, sb re-hashes and takes car0 and car1
    victim, survivor = "sa", "sb"
    moved = [car for car in CARS if expect[car] == victim]
    with lock:
        last_victim_ns = max(t for car in moved for t, s in got[car] if s == victim)
    t_kill = time.monotonic_ns()
    procs[victim].send_signal(signal.SIGKILL)
    procs[victim].wait(timeout=10)
    assert publish_until(lambda: all(count(car, survivor, t_kill) >= 3 for car in moved), 30), got
    with lock:
        first = {car: min(t for t, s in got[car] if s == survivor and t >= t_kill) for car in moved}
        kept = {car: count(car, survivor, t_kill) for car in CARS if expect[car] == survivor}
        late_victim = sum(1 for car in moved for t, s in got[car] if s == victim and t > t_kill + 100_000_000)
    resume_ms = {car: (t - t_kill) / 1e6 for car, t in first.items()}
    gap_ms = {car: (t - last_victim_ns) / 1e6 for car, t in first.items()}
    print(
        f"sharding: {victim} killed; {survivor} took {moved}: first prediction {resume_ms} ms after the kill "
        f"(gap since {victim}'s last {gap_ms} ms; target ≤ 1000)"
    )
    assert late_victim == 0
    assert all(n > 0 for n in kept.values())  # the survivor kept its own cars
    # the bound holds on a loaded box: lease 1 s + a window of 5 frames + scheduling; the target is 1 s
    assert max(resume_ms.values()) < 5000
    assert np.isfinite(list(resume_ms.values())).all()

    # sa comes back: it takes car0 and car1 again, and sb lets go of them
    restart(victim)
    deadline = time.monotonic() + 240
    while victim not in _alive(router):
        assert procs[victim].poll() is None, procs[victim].stdout.read()
        assert time.monotonic() < deadline, "restarted server not ready"
        publish_until(lambda: False, 0.3)  # the survivor keeps driving every car meanwhile
    t_join = time.monotonic_ns()
    assert publish_until(lambda: all(count(car, victim, t_join) >= 5 for car in moved), 30), got
    with lock:
        back = {car: min(t for t, s in got[car] if s == victim and t >= t_join) for car in moved}
        last_survivor = {car: max(t for t, s in got[car] if s == survivor) for car in moved}
    publish_until(lambda: False, 0.5)
    with lock:
        still = {car: sum(1 for t, s in got[car] if s == survivor and t > last_survivor[car]) for car in moved}
    handover_ms = {car: (back[car] - last_survivor[car]) / 1e6 for car in moved}
    print(f"sharding: {victim} back; it serves {moved} again: gap from {survivor}'s last to its first {handover_ms} ms")
    assert still == dict.fromkeys(moved, 0)  # sb stopped serving them (nothing from sb since, in 0.5 s more)
    assert all(count(car, survivor, t_join) > 0 for car in CARS if expect[car] == survivor)
    sub.undeclare()


def test_behind_the_deployment_acl_servers_see_each_other_and_no_impostor(tmp_path):
    """Sharding needs each server to see the others' tokens through the router's access control."""
    zenoh = pytest.importorskip("zenoh")
    pytest.importorskip("cryptography")
    from launcher.certs import ensure_ca, issue
    from launcher.router import deployment_acl
    from protocol import keys
    from protocol.zenoh_config import ZenohSettings, ZenohTls
    from tests.net_helpers import free_port, wait_for

    ensure_ca(tmp_path)
    for cn in ("router", "server-sa", "server-sb", "controller-A"):
        issue(tmp_path, cn)

    def tls(cn: str) -> ZenohTls:
        return ZenohTls(ca=tmp_path / "ca.pem", cert=tmp_path / f"{cn}.pem", key=tmp_path / f"{cn}.key", mtls=True)

    ep = f"tls/127.0.0.1:{free_port()}"
    acl = deployment_acl(["A"], ["sa", "sb"])
    router = zenoh.open(
        zenoh.Config.from_json5(
            ZenohSettings(mode="router", listen=[ep], tls=tls("router"), access_control=acl).to_json5()
        )
    )
    sessions = {
        cn: zenoh.open(
            zenoh.Config.from_json5(
                ZenohSettings(mode="client", connect=[ep], tls=tls(cn), connect_timeout_ms=3000).to_json5()
            )
        )
        for cn in ("server-sa", "server-sb", "controller-A")
    }
    try:
        seen: list[str] = []
        sub = (
            sessions["server-sa"]
            .liveliness()
            .declare_subscriber(keys.alive_pattern("server"), lambda s: seen.append(str(s.key_expr)), history=True)
        )
        fake = sessions["controller-A"].liveliness().declare_token(keys.alive("server", "evil"))
        sb = sessions["server-sb"].liveliness().declare_token(keys.alive("server", "sb"))
        assert wait_for(lambda: keys.alive("server", "sb") in seen, 10), seen

        def alive_now() -> list[str]:
            replies = sessions["server-sa"].liveliness().get(keys.alive_pattern("server"), timeout=2)
            return [str(r.ok.key_expr) for r in replies if r.ok]

        # the synchronous read a joining server does, too (retried: on a loaded box one read came back empty)
        got = wait_for(alive_now, 10, every_s=0.2)
        assert got == [keys.alive("server", "sb")]
        time.sleep(0.3)
        assert set(seen) == {keys.alive("server", "sb")}  # not the controller's fake server
        for ent in (sub, fake, sb):
            ent.undeclare()
    finally:
        for s in sessions.values():
            s.close()
        router.close()
