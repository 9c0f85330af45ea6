"""F1 UDP decode benchmark: protocol.f1 vs the independent decoders on the same bytes.

    .venv/bin/python benchmarks/bench_f1_decode.py [--repeat 7] [--quick]

1. per-datagram decode (streaming): every datagram of the F1 2019 capture vs f1-2019-telemetry, and
   of the F1 25 capture vs f1-packets 2025.1.1. "Decode" = build a typed object whose fields can
   be read, then read two fields (the header's session time and one body field of the player's
   car, the same two for both libraries). Also shown: decode alone, and ours through numpy.
2. batch: f1.decode_capture of f1-25-catalunya.pcap into one structured array per packet type
   (every field of every datagram) vs the peer decoding datagram by datagram, (a) building the
   same columns (every leaf field into per-field lists → numpy), (b) extracting only the player
   car's ego columns, (c) decoding only. Both sides start from the datagrams in memory; ours is
   also timed from the pcap file.
Figures are best-of-N wall times; ratios are peer / ours measured in this run.
"""

from __future__ import annotations

import argparse
import ctypes
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from protocol import f1  # noqa: E402

CAPTURES = ROOT / ".." / "shared" / "data" / "captures"

# one body field per packet id: (our key with the player index as "P", peer 2019 getter, peer 2025 getter)
BODY_2019: dict[int, tuple[Any, Callable[[Any, int], Any]]] = {
    0: (("car_motion_data", "P", "world_position_x"), lambda p, i: p.carMotionData[i].worldPositionX),
    1: ("track_length", lambda p, i: p.trackLength),
    2: (("lap_data", "P", "lap_distance"), lambda p, i: p.lapData[i].lapDistance),
    3: ("event_string_code", lambda p, i: p.eventStringCode),
    4: ("num_active_cars", lambda p, i: p.numActiveCars),
    5: (("car_setups", "P", "front_wing"), lambda p, i: p.carSetups[i].frontWing),
    6: (("car_telemetry_data", "P", "speed"), lambda p, i: p.carTelemetryData[i].speed),
    7: (("car_status_data", "P", "fuel_in_tank"), lambda p, i: p.carStatusData[i].fuelInTank),
}
BODY_2025: dict[int, tuple[Any, Callable[[Any, int], Any]]] = {
    0: (("car_motion_data", "P", "world_position_x"), lambda p, i: p.car_motion_data[i].world_position_x),
    1: ("track_length", lambda p, i: p.track_length),
    2: (("lap_data", "P", "lap_distance"), lambda p, i: p.lap_data[i].lap_distance),
    3: ("event_string_code", lambda p, i: p.event_string_code),
    4: ("num_active_cars", lambda p, i: p.num_active_cars),
    5: (("car_setup_data", "P", "front_wing"), lambda p, i: p.car_setup_data[i].front_wing),
    6: (("car_telemetry_data", "P", "speed"), lambda p, i: p.car_telemetry_data[i].speed),
    7: (("car_status_data", "P", "fuel_in_tank"), lambda p, i: p.car_status_data[i].fuel_in_tank),
    8: ("num_cars", lambda p, i: p.num_cars),
    9: ("num_players", lambda p, i: p.num_players),
    10: (("car_damage_data", "P", "floor_damage"), lambda p, i: p.car_damage_data[i].floor_damage),
    11: ("num_laps", lambda p, i: p.num_laps),
    12: ("fitted_idx", lambda p, i: p.fitted_idx),
    13: ("front_wheels_angle", lambda p, i: p.front_wheels_angle),
    14: (
        ("player_session_best_data_set", "lap_time_in_ms"),
        lambda p, i: p.player_session_best_data_set.lap_time_in_ms,
    ),
    15: ("num_laps", lambda p, i: p.num_laps),
}


def best(fn: Callable[[], Any], repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def per_datagram(
    title: str, datagrams: list[bytes], peer_decode: Callable[[bytes], Any], table: dict, loops: int, repeat: int
) -> list[tuple[str, float]]:
    """ns per datagram for ours and the peer over the capture's datagrams (each `loops` times)."""
    work: list[tuple[bytes, Any, Callable[[Any, int], Any]]] = []
    for d in datagrams:
        pkt = f1.decode(d)
        key, getter = table[pkt.packet_id]
        if isinstance(key, tuple):
            key = tuple(pkt.player_car_index if k == "P" else k for k in key)
        work.append((d, key, getter))
    # both sides must see the same values
    for d, key, getter in work:
        pkt, peer = f1.decode(d), peer_decode(d)
        ours_v, peer_v = pkt[key], getter(peer, pkt.player_car_index)
        if isinstance(ours_v, (bytes, np.bytes_)):
            ours_v = bytes(ours_v)
            peer_v = bytes(peer_v)
        assert ours_v == peer_v, (key, ours_v, peer_v)
    work = work * loops
    n = len(work)
    decode = f1.decode
    peer_hdr_time = (lambda p: p.header.sessionTime) if "2019" in title else (lambda p: p.header.session_time)
    player = [f1.decode(d).player_car_index for d, _, _ in work]

    def ours() -> None:
        for d, key, _ in work:
            p = decode(d)
            _ = p.session_time
            _ = p[key]

    def ours_numpy() -> None:
        for d, key, _ in work:
            p = decode(d)
            p.data["header"]["session_time"]
            v = p.data
            for k in key if isinstance(key, tuple) else (key,):
                v = v[k]

    def ours_decode_only() -> None:
        for d, _, _ in work:
            decode(d)

    def peer() -> None:
        for (d, _, getter), i in zip(work, player, strict=True):
            p = peer_decode(d)
            peer_hdr_time(p)
            getter(p, i)

    def peer_decode_only() -> None:
        for d, _, _ in work:
            peer_decode(d)

    t_ours, t_peer = best(ours, repeat), best(peer, repeat)
    t_np = best(ours_numpy, repeat)
    t_od, t_pd = best(ours_decode_only, repeat), best(peer_decode_only, repeat)
    print(f"\n{title}: {len(datagrams)} datagrams x {loops} loops, best of {repeat}")
    print(
        f"  decode + 2 field reads  ours {t_ours / n * 1e9:7.0f} ns   peer {t_peer / n * 1e9:7.0f} ns   ratio {t_peer / t_ours:5.2f}x"
    )
    print(
        f"  decode only             ours {t_od / n * 1e9:7.0f} ns   peer {t_pd / n * 1e9:7.0f} ns   ratio {t_pd / t_od:5.2f}x"
    )
    print(
        f"  ours via numpy view     ours {t_np / n * 1e9:7.0f} ns   (peer decode + reads: ratio {t_peer / t_np:5.2f}x)"
    )
    return [("per-datagram " + title, t_peer / t_ours)]


def ctypes_leaves(value: Any, out: list) -> None:
    """Every leaf of a ctypes value, in field order (what the peer needs to build columns)."""
    if isinstance(value, ctypes.Array):
        for v in value:
            ctypes_leaves(v, out)
    elif isinstance(value, ctypes.Union):
        out.append(bytes(value))
    elif isinstance(value, ctypes.Structure):
        for name, _ in value._fields_:
            ctypes_leaves(getattr(value, name), out)
    else:
        out.append(value)


def batch(items: list[tuple[float, bytes]], path: Path, repeat: int, quick: bool) -> list[tuple[str, float]]:
    import f1.packets as p25

    datagrams = [d for _, d in items]

    def ours() -> Any:
        return f1.decode_capture(items)

    def ours_file() -> Any:
        return f1.decode_capture(path)

    def peer_decode_only() -> None:
        for d in datagrams:
            p25.resolve(d)

    def peer_ego_columns() -> dict:
        cols: dict[str, list] = {
            k: []
            for k in ("x", "y", "z", "vx", "vy", "vz", "speed", "throttle", "steer", "brake", "gear", "lap_distance")
        }
        for d in datagrams:
            p = p25.resolve(d)
            pid, i = p.header.packet_id, p.header.player_car_index
            if pid == 0:
                m = p.car_motion_data[i]
                for k, v in zip(
                    ("x", "y", "z", "vx", "vy", "vz"),
                    (
                        m.world_position_x,
                        m.world_position_y,
                        m.world_position_z,
                        m.world_velocity_x,
                        m.world_velocity_y,
                        m.world_velocity_z,
                    ),
                    strict=True,
                ):
                    cols[k].append(v)
            elif pid == 6:
                c = p.car_telemetry_data[i]
                for k in ("speed", "throttle", "steer", "brake", "gear"):
                    cols[k].append(getattr(c, k))
            elif pid == 2:
                cols["lap_distance"].append(p.lap_data[i].lap_distance)
        return {k: np.array(v) for k, v in cols.items()}

    def peer_all_columns() -> dict:
        rows: dict[int, list[list]] = {}
        for d in datagrams:
            p = p25.resolve(d)
            leaves: list = []
            ctypes_leaves(p, leaves)
            rows.setdefault(p.header.packet_id, []).append(leaves)
        return {pid: [np.array(col) for col in zip(*r, strict=True)] for pid, r in rows.items()}

    arrays = ours()
    assert arrays.decoded == len(items) and arrays.rejection_counts.total == 0
    t_ours = best(ours, repeat)
    t_file = best(ours_file, repeat)
    t_dec = best(peer_decode_only, repeat)
    t_ego = best(peer_ego_columns, repeat)
    t_all = best(peer_all_columns, 1 if quick else max(1, repeat // 3))
    n = len(items)
    print(f"\nbatch: {path.name}, {n} datagrams, best of {repeat}")
    print(
        f"  ours decode_capture(datagrams)       {t_ours * 1e3:9.1f} ms  ({t_ours / n * 1e9:6.0f} ns/datagram, all fields)"
    )
    print(f"  ours decode_capture(pcap path)       {t_file * 1e3:9.1f} ms  (incl. reading the pcap)")
    print(f"  peer loop, all fields into columns   {t_all * 1e3:9.1f} ms  ratio {t_all / t_ours:7.1f}x  (same output)")
    print(
        f"  peer loop, player ego columns only   {t_ego * 1e3:9.1f} ms  ratio {t_ego / t_ours:7.1f}x  (far less output)"
    )
    print(f"  peer loop, decode only (no fields)   {t_dec * 1e3:9.1f} ms  ratio {t_dec / t_ours:7.1f}x  (no output)")
    return [("batch vs peer all-columns loop", t_all / t_ours), ("batch vs peer ego-columns loop", t_ego / t_ours)]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--quick", action="store_true", help="fewer loops (smoke run)")
    args = ap.parse_args()
    try:
        import f1.packets as p25
        import f1_2019_telemetry.packets as p19
    except ImportError as exc:
        print(f"needs the dev dependencies f1-2019-telemetry and f1-packets==2025.1.1: {exc}")
        return 2
    c19, c25 = CAPTURES / "f1-2019-catalunya-fixtures.pcap", CAPTURES / "f1-25-catalunya.pcap"
    if not c19.exists() or not c25.exists():
        print(f"needs the shared captures in {CAPTURES.resolve()}")
        return 2
    d19 = [d for _, d in f1.read_capture(c19)]
    items25 = list(f1.read_capture(c25))
    d25 = [d for _, d in items25]
    loops = 200 if args.quick else 2000
    ratios = per_datagram("F1 2019 vs f1-2019-telemetry", d19, p19.unpack_udp_packet, BODY_2019, loops, args.repeat)
    ratios += per_datagram(
        "F1 25 vs f1-packets 2025.1.1", d25, p25.resolve, BODY_2025, 1 if args.quick else 2, args.repeat
    )
    ratios += batch(items25, c25, args.repeat, args.quick)
    print("\nsummary (peer time / our time; targets: per-datagram >= 3x, batch >= 30x)")
    for name, r in ratios:
        print(f"  {name:45s} {r:7.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
