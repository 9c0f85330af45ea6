"""Property tests: random bytes never crash decode; encode → decode round-trips every layout."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from f1_helpers import capture_items
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocol import f1

LAYOUTS = f1.layouts()
LAYOUT_IDS = [f"{lay.packet_format}-{lay.name}" for lay in LAYOUTS]


def _header_prefix(fmt: int, pid: int) -> bytes:
    """The first bytes of a header: format, (game year), versions, packet id."""
    if fmt >= 2023:
        return struct.pack("<HBBBBB", fmt, fmt % 100, 1, 0, 1, pid)
    return struct.pack("<HBBBB", fmt, 1, 0, 1, pid)


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=2000))
def test_random_bytes_never_raise(data: bytes) -> None:
    for candidate in (data, bytearray(data), memoryview(data)):
        result = f1.decode(candidate)
        assert isinstance(result, (f1.Packet, f1.Rejection))
        if isinstance(result, f1.Rejection):
            assert result.reason and result.size == len(data)


@settings(max_examples=300, deadline=None)
@given(
    fmt=st.sampled_from([*f1.FORMATS, 2018, 2027, 0]),
    pid=st.integers(0, 20),
    tail=st.binary(max_size=1600),
)
def test_plausible_headers_with_random_bodies_never_raise(fmt: int, pid: int, tail: bytes) -> None:
    data = _header_prefix(fmt, pid) + tail
    result = f1.decode(data)
    if fmt not in f1.FORMATS:
        assert result.kind is f1.RejectionKind.UNKNOWN_FORMAT
        assert str(fmt) in result.reason
        return
    try:
        lay = f1.layout(fmt, pid)
    except KeyError:
        if len(data) >= f1.packet.format_layouts(fmt).header_size:
            assert result.kind is f1.RejectionKind.UNKNOWN_PACKET_ID
        return
    if len(data) == lay.size:
        assert result.ok and result.packet_id == pid
        result.to_dict()
    else:
        assert isinstance(result, f1.Rejection)
        assert result.kind in (f1.RejectionKind.WRONG_SIZE, f1.RejectionKind.TOO_SHORT)


@pytest.mark.parametrize("obj", [None, 5, 3.0, "text", object(), [1, 2, 3], np.zeros(3, np.float32)])
def test_non_bytes_inputs_are_rejected_or_viewed(obj: object) -> None:
    result = f1.decode(obj)
    assert isinstance(result, f1.Rejection)
    assert result.kind in (f1.RejectionKind.NOT_BYTES, f1.RejectionKind.TOO_SHORT, f1.RejectionKind.UNKNOWN_FORMAT)


def test_truncated_and_padded_capture_datagrams_are_rejected() -> None:
    for name in ("f1-2019-catalunya-fixtures.pcap", "f1-2023-fixtures.pcap"):
        for _, payload in capture_items(name):
            for cut in (1, 5, len(payload) // 2, len(payload) - 3):
                r = f1.decode(payload[: len(payload) - cut])
                assert isinstance(r, f1.Rejection)
                assert r.kind in (f1.RejectionKind.WRONG_SIZE, f1.RejectionKind.TOO_SHORT)
            r = f1.decode(payload + b"\0")
            assert r.kind is f1.RejectionKind.WRONG_SIZE and "too long" in r.reason


def test_unknown_packet_ids() -> None:
    r = f1.decode(_header_prefix(2019, 8) + bytes(100))
    assert r.kind is f1.RejectionKind.UNKNOWN_PACKET_ID and "packet id 8" in r.reason
    r = f1.decode(_header_prefix(2025, 16) + bytes(100))
    assert r.kind is f1.RejectionKind.UNKNOWN_PACKET_ID


@pytest.mark.parametrize("lay", LAYOUTS, ids=LAYOUT_IDS)
@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_random_bytes_of_every_layout_round_trip(lay: f1.Layout, data: st.DataObject) -> None:
    body = data.draw(st.binary(min_size=lay.size, max_size=lay.size))
    raw = bytearray(body)
    prefix = _header_prefix(lay.packet_format, lay.packet_id)
    raw[: len(prefix)] = prefix
    raw = bytes(raw)
    pkt = f1.decode(raw)
    assert pkt.ok and pkt.layout is lay
    assert f1.encode(pkt.data) == raw
    assert f1.encode(pkt) == raw
    pkt.to_dict()
    again = f1.decode(bytearray(raw))
    assert again.ok and again.data.tobytes() == raw


def _leaves(dt: np.dtype, path: tuple = ()) -> list[tuple[tuple, np.dtype]]:
    """Every scalar leaf path of a dtype, e.g. ("car_motion_data", 3, "yaw")."""
    if dt.subdtype is not None:
        base, shape = dt.subdtype
        out = []
        for index in np.ndindex(*shape):
            out += _leaves(base, path + index)
        return out
    if dt.names is not None:
        fields = dt.names
        if len({dt.fields[n][1] for n in fields}) < len(fields):  # union: fill its largest member
            fields = (max(fields, key=lambda n: dt.fields[n][0].itemsize),)
        out = []
        for name in fields:
            out += _leaves(dt.fields[name][0], (*path, name))
        return out
    return [(path, dt)]


def _random_value(rng: np.random.Generator, dt: np.dtype):
    if dt.kind == "f":
        return dt.type(rng.normal(0, 1000))
    if dt.kind in "iu":
        info = np.iinfo(dt)
        return dt.type(rng.integers(info.min, info.max, endpoint=True))
    if dt.kind == "S":
        return bytes(rng.integers(65, 91, size=int(rng.integers(1, dt.itemsize + 1)), dtype=np.uint8))
    raise AssertionError(dt)


def _set(rec, path: tuple, value) -> None:
    target = rec
    for part in path[:-1]:
        target = target[part]
    target[path[-1]] = value


@pytest.mark.parametrize("lay", LAYOUTS, ids=LAYOUT_IDS)
@settings(max_examples=3, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**32 - 1))
def test_field_values_round_trip_through_new_packet(lay: f1.Layout, seed: int) -> None:
    rng = np.random.default_rng(seed)
    rec = f1.new_packet(lay.packet_format, lay.packet_id)
    leaves = [(p, dt) for p, dt in _leaves(lay.dtype) if p[0] != "header"]
    chosen = [leaves[i] for i in rng.choice(len(leaves), size=min(60, len(leaves)), replace=False)]
    values = {}
    for path, dt in chosen:
        values[path] = _random_value(rng, dt)
        _set(rec, path, values[path])
    rec["header"]["session_time"] = np.float32(12.5)
    rec["header"]["frame_identifier"] = 4242
    pkt = f1.decode(f1.encode(rec))
    assert pkt.ok and pkt.layout is lay
    assert pkt.session_time == 12.5 and pkt.frame_identifier == 4242
    assert pkt.data["header"]["packet_version"] == 1
    for path, value in values.items():
        got = pkt[path]
        if isinstance(value, bytes):
            assert got == value
        elif np.isnan(value):
            assert np.isnan(got)
        else:
            assert got == value, path


def test_new_packet_header_defaults() -> None:
    for fmt in f1.FORMATS:
        rec = f1.new_packet(fmt, f1.PacketId.MOTION)
        h = rec["header"]
        assert h["packet_format"] == fmt and h["packet_id"] == 0 and h["packet_version"] == 1
        assert h["game_major_version"] >= 1
        if fmt >= 2023:
            assert h["game_year"] == {2023: 23, 2024: 24, 2025: 25, 2026: 25}[fmt]  # 2026: F1 25 v1.20+
        if fmt >= 2020:
            assert h["secondary_player_car_index"] == 255
        assert "game_year" not in h.dtype.names or fmt >= 2023
    assert "game_year" not in f1.new_packet(2019, 0)["header"].dtype.names


def test_encode_rejects_foreign_records() -> None:
    with pytest.raises(TypeError):
        f1.encode(b"bytes")
    with pytest.raises(ValueError):
        f1.encode(np.zeros(3, f1.layout(2019, 0).dtype))
    with pytest.raises(KeyError):
        f1.new_packet(2019, f1.PacketId.CAR_DAMAGE)
    with pytest.raises(KeyError):
        f1.new_packet(2030, 0)


def test_event_union_shows_only_the_live_member() -> None:
    rec = f1.new_packet(2024, f1.PacketId.EVENT)
    rec["event_string_code"] = b"COLL"
    rec["event_details"]["collision"]["vehicle1_idx"] = 3
    rec["event_details"]["collision"]["vehicle2_idx"] = 7
    d = f1.decode(f1.encode(rec)).to_dict()
    assert d["event_string_code"] == "COLL"
    assert d["event_details"] == {"collision": {"vehicle1_idx": 3, "vehicle2_idx": 7}}
    rec["event_string_code"] = b"SSTA"
    assert f1.decode(f1.encode(rec)).to_dict()["event_details"] == {}


def test_streaming_view_is_zero_copy_and_fast_reads_agree_with_numpy() -> None:
    payload = bytearray(next(d for _, d in capture_items("f1-25-catalunya.pcap") if d[6] == 0))
    pkt = f1.decode(payload)
    assert np.shares_memory(pkt.data, np.frombuffer(payload, np.uint8))
    for car in (0, 7, 21):
        for name in ("world_position_x", "world_forward_dir_z", "yaw"):
            assert pkt["car_motion_data", car, name] == pkt.data["car_motion_data"][car][name]
    assert pkt.session_time == pkt.header["session_time"]
    assert pkt.player_car_index == pkt.header["player_car_index"]
    assert pkt["session_uid"] == pkt.session_uid
    with pytest.raises(KeyError):
        pkt["no_such_field"]
    with pytest.raises(IndexError):
        pkt["car_motion_data", 22, "yaw"]


@pytest.mark.parametrize("lay", LAYOUTS, ids=LAYOUT_IDS)
def test_fast_table_agrees_with_the_checked_path(lay: f1.Layout) -> None:
    """The byte-indexed table must accept exactly the datagrams the step-by-step checks accept."""
    base = bytearray(f1.encode(f1.new_packet(lay.packet_format, lay.packet_id)))
    pid_offset = f1.packet.format_layouts(lay.packet_format).pid_offset
    free = 6 if pid_offset == 5 else 5  # the byte next to the packet id that the id does not use
    for value in range(256):  # session_uid's low byte (2019-2022) / packet_version (2023+)
        raw = bytearray(base)
        raw[free] = value
        fast, checked = f1.decode(bytes(raw)), f1.packet._decode_checked(bytes(raw))
        assert fast.ok and type(fast) is type(checked) is lay.cls
    for size in (lay.size - 1, lay.size + 1):
        raw = bytes(base[:size]) if size < lay.size else bytes(base) + b"\0"
        assert f1.decode(raw).kind is f1.RejectionKind.WRONG_SIZE
    wrong_high = bytearray(base)
    wrong_high[1] ^= 0x01  # same low byte, another format
    assert f1.decode(bytes(wrong_high)).kind is f1.RejectionKind.UNKNOWN_FORMAT
    unknown_id = bytearray(base)
    unknown_id[pid_offset] = 200
    assert f1.decode(bytes(unknown_id)).kind is f1.RejectionKind.UNKNOWN_PACKET_ID


def test_decode_makes_no_numpy_view_until_asked() -> None:
    payload = bytearray(next(d for _, d in capture_items("f1-25-catalunya.pcap") if d[6] == 0))
    pkt = f1.decode(payload)
    assert not hasattr(pkt, "_data") and not hasattr(pkt, "_header")
    assert pkt["car_motion_data", 2, "yaw"] == pkt.layout.readers["car_motion_data", 2, "yaw"](payload)[0]
    assert not hasattr(pkt, "_data")  # struct reads leave numpy alone
    header = pkt.header
    assert not hasattr(pkt, "_data") and pkt.header is header
    assert header.dtype == pkt.layout.header_dtype
    assert np.shares_memory(header, np.frombuffer(payload, np.uint8))
    assert header.tobytes() == bytes(payload[: header.dtype.itemsize])
    assert pkt.data["header"].tobytes() == header.tobytes()
    fresh = f1.decode(bytes(payload))
    assert fresh.data["header"] == fresh.header  # header taken from an existing full view


@pytest.mark.parametrize("lay", LAYOUTS, ids=LAYOUT_IDS)
def test_every_scalar_leaf_read_agrees_with_numpy(lay: f1.Layout) -> None:
    rng = np.random.default_rng(lay.size)
    raw = bytearray(rng.integers(0, 256, lay.size, dtype=np.uint8).tobytes())
    prefix = _header_prefix(lay.packet_format, lay.packet_id)
    raw[: len(prefix)] = prefix
    pkt = f1.decode(bytes(raw))
    assert pkt.ok
    for path, _ in _leaves(lay.dtype):
        expected = pkt.data
        for part in path:
            expected = expected[part]
        for _ in range(2):  # first read fills the reader cache, the second goes through it
            got = pkt[path]
            assert got == expected or (np.isnan(expected) and np.isnan(got)), path
        assert path in lay.readers
    container = ("car_motion_data", 0) if lay.packet_id == f1.PacketId.MOTION else "header"
    assert isinstance(pkt[container], np.void) and container not in lay.readers
