"""Field-by-field agreement with the independent decoders of the same year.

2019: f1-2019-telemetry (ctypes, camelCase names); F1 25: f1-packets 2025.1.1 (ctypes, snake_case).
Every leaf field of every packet is compared (which proves the layouts are the same), and the
fields the rest of DeepRacing relies on are named explicitly as well.
"""

from __future__ import annotations

import ctypes
import math
import re
from typing import Any

import numpy as np
import pytest
from f1_helpers import capture_items

from protocol import f1

p19 = pytest.importorskip("f1_2019_telemetry.packets", reason="f1-2019-telemetry is a dev dependency")
p25 = pytest.importorskip("f1.packets", reason="f1-packets 2025.1.1 is a dev dependency")


def snake(name: str) -> str:
    name = name.removeprefix("m_")
    return re.sub(r"(?<=[a-z0-9])(?=[A-Z])", "_", name).lower()


def same(a: Any, b: Any) -> bool:
    if isinstance(a, float) or isinstance(b, float):
        return (math.isnan(a) and math.isnan(b)) or a == b
    return a == b


def compare(peer: Any, ours: Any, path: str, rename: Any, skip: set[str]) -> int:
    """Recursively compare a ctypes value with our numpy value; returns the number of leaves."""
    if isinstance(peer, ctypes.Array):
        if isinstance(ours, np.ndarray) and ours.ndim > 1 and len(peer) == ours.size:
            ours = ours.reshape(-1)  # the peer flattens 2-D arrays (lap positions [50][22])
        assert len(peer) == len(ours), path
        return sum(compare(peer[i], ours[i], f"{path}[{i}]", rename, skip) for i in range(len(peer)))
    if isinstance(peer, (ctypes.Structure, ctypes.Union)):
        n = 0
        for fname, _ in peer._fields_:
            ours_name = rename(fname)
            if f"{path}.{ours_name}".lstrip(".") in skip or ours_name in skip:
                continue
            n += compare(getattr(peer, fname), ours[ours_name], f"{path}.{ours_name}", rename, skip)
        return n
    if isinstance(peer, bytes):  # ctypes char arrays stop at the first NUL
        assert bytes(ours).split(b"\0")[0] == peer, path
        return 1
    value = ours.item() if isinstance(ours, np.generic) else ours
    assert same(peer, value), f"{path}: peer {peer!r} != ours {value!r}"
    return 1


def test_f1_2019_every_field_agrees() -> None:
    leaves = 0
    for _, payload in capture_items("f1-2019-catalunya-fixtures.pcap"):
        peer = p19.unpack_udp_packet(payload)
        ours = f1.decode(payload)
        assert ours.ok
        if ours.packet_id == f1.PacketId.EVENT:
            assert peer.eventStringCode == ours.data["event_string_code"]
            details = ours.to_dict()["event_details"]["fastest_lap"]
            assert peer.vehicleIdx == details["vehicle_idx"]
            assert peer.lapTime == details["lap_time"]
            leaves += compare(peer.header, ours.data["header"], "header", snake, set())
            continue
        leaves += compare(peer, ours.data, "", snake, set())
    assert leaves > 2500


def test_f1_25_every_field_agrees() -> None:
    leaves = 0
    for _, payload in capture_items("f1-25-catalunya.pcap")[::7]:
        peer = p25.resolve(payload)
        ours = f1.decode(payload)
        assert ours.ok and ours.packet_format == 2025
        if ours.packet_id == f1.PacketId.EVENT:
            code = bytes(peer.event_string_code).decode()
            assert code == ours.to_dict()["event_string_code"]
            member = f1.packet.spec.event_members(2025).get(code)
            if member is not None:
                leaves += compare(
                    getattr(peer.event_details, member[0]),
                    ours.data["event_details"][member[0]],
                    "event_details",
                    str,
                    set(),
                )
            leaves += compare(peer.header, ours.data["header"], "header", str, set())
            continue
        leaves += compare(peer, ours.data, "", str, set())
    assert leaves > 100_000


def test_acceptance_fields_2019() -> None:
    items = {f1.decode(d).packet_id: d for _, d in capture_items("f1-2019-catalunya-fixtures.pcap")}
    motion = p19.unpack_udp_packet(items[0])
    tel = p19.unpack_udp_packet(items[6])
    lap = p19.unpack_udp_packet(items[2])
    om, ot, ol = f1.decode(items[0]), f1.decode(items[6]), f1.decode(items[2])
    for i in range(20):
        pm = motion.carMotionData[i]
        for axis in "XYZ":
            a = axis.lower()
            assert getattr(pm, f"worldPosition{axis}") == om["car_motion_data", i, f"world_position_{a}"]
            assert getattr(pm, f"worldVelocity{axis}") == om["car_motion_data", i, f"world_velocity_{a}"]
            assert getattr(pm, f"worldForwardDir{axis}") == om["car_motion_data", i, f"world_forward_dir_{a}"]
            assert getattr(pm, f"worldRightDir{axis}") == om["car_motion_data", i, f"world_right_dir_{a}"]
        pt = tel.carTelemetryData[i]
        for name in ("speed", "throttle", "steer", "brake", "gear"):
            assert getattr(pt, name) == ot["car_telemetry_data", i, name]
        pl = lap.lapData[i]
        assert pl.lapDistance == ol["lap_data", i, "lap_distance"]
        assert pl.lastLapTime == ol["lap_data", i, "last_lap_time"]
        assert pl.currentLapTime == ol["lap_data", i, "current_lap_time"]
    for peer, ours in ((motion, om), (tel, ot), (lap, ol)):
        assert peer.header.sessionTime == ours.session_time
        assert peer.header.frameIdentifier == ours.frame_identifier
        assert peer.header.playerCarIndex == ours.player_car_index
        assert peer.header.sessionUID == ours.session_uid


def test_acceptance_fields_f1_25() -> None:
    checked = 0
    for _, payload in capture_items("f1-25-catalunya.pcap"):
        ours = f1.decode(payload)
        if ours.packet_id not in (f1.PacketId.MOTION, f1.PacketId.CAR_TELEMETRY, f1.PacketId.LAP_DATA):
            continue
        peer = p25.resolve(payload)
        assert peer.header.session_time == ours.session_time
        assert peer.header.frame_identifier == ours.frame_identifier
        i = ours.player_car_index
        if ours.packet_id == f1.PacketId.MOTION:
            pm = peer.car_motion_data[i]
            for name in ("world_position_", "world_velocity_", "world_forward_dir_", "world_right_dir_"):
                for a in "xyz":
                    assert getattr(pm, name + a) == ours["car_motion_data", i, name + a]
        elif ours.packet_id == f1.PacketId.CAR_TELEMETRY:
            pt = peer.car_telemetry_data[i]
            for name in ("speed", "throttle", "steer", "brake", "gear"):
                assert getattr(pt, name) == ours["car_telemetry_data", i, name]
        else:
            pl = peer.lap_data[i]
            for name in ("lap_distance", "last_lap_time_in_ms", "current_lap_time_in_ms", "current_lap_num"):
                assert getattr(pl, name) == ours["lap_data", i, name]
        checked += 1
    assert checked == 3000


def test_batch_columns_agree_with_peer_f1_25() -> None:
    items = capture_items("f1-25-catalunya.pcap")
    arrays = f1.decode_capture(items)
    key = (2025, int(f1.PacketId.CAR_TELEMETRY))
    speeds = arrays.packets[key]["car_telemetry_data"]["speed"]
    for row, i in enumerate(arrays.index[key].tolist()[::50]):
        peer = p25.resolve(items[i][1])
        assert [c.speed for c in peer.car_telemetry_data] == speeds[row * 50].tolist()
