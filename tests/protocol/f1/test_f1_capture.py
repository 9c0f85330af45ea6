"""pcap / pcapng readers against files written here byte by byte (both byte orders, link types)."""

from __future__ import annotations

import struct
from pathlib import Path

import pytest
from f1_helpers import capture_items, capture_path
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocol import f1
from protocol.f1.capture import (
    LINKTYPE_ETHERNET,
    LINKTYPE_LINUX_SLL,
    LINKTYPE_LINUX_SLL2,
    LINKTYPE_LOOP,
    LINKTYPE_NULL,
    LINKTYPE_RAW,
    CaptureStats,
)


# ------------------------------------------------------------------------------ frame builders
def ipv4_udp(payload: bytes, sport: int = 20777, dport: int = 20777, proto: int = 17, frag: int = 0) -> bytes:
    udp = struct.pack(">HHHH", sport, dport, 8 + len(payload), 0) + payload
    total = 20 + len(udp)
    ip = struct.pack(
        ">BBHHHBBH4s4s", 0x45, 0, total, 1, frag, 64, proto, 0, bytes([127, 0, 0, 1]), bytes([127, 0, 0, 1])
    )
    return ip + udp


def ipv6_udp(payload: bytes, with_hop_by_hop: bool = False) -> bytes:
    udp = struct.pack(">HHHH", 20777, 20777, 8 + len(payload), 0) + payload
    ext = b""
    nxt = 17
    if with_hop_by_hop:
        ext = bytes([17, 0]) + bytes(6)  # next header UDP, length 0 (8 bytes)
        nxt = 0
    ip = struct.pack(">IHBB16s16s", 6 << 28, len(ext) + len(udp), nxt, 64, bytes(15) + b"\1", bytes(15) + b"\1")
    return ip + ext + udp


def ethernet(ip: bytes, vlan: bool = False) -> bytes:
    etype = 0x86DD if ip[0] >> 4 == 6 else 0x0800
    head = bytes(6) + bytes(6)
    if vlan:
        head += struct.pack(">HH", 0x8100, 42)
    return head + struct.pack(">H", etype) + ip


def frame(linktype: int, ip: bytes, endian: str = "<") -> bytes:
    if linktype == LINKTYPE_ETHERNET:
        return ethernet(ip)
    if linktype == LINKTYPE_NULL:
        return struct.pack(endian + "I", 2 if ip[0] >> 4 == 4 else 30) + ip
    if linktype == LINKTYPE_LOOP:
        return struct.pack(">I", 2 if ip[0] >> 4 == 4 else 30) + ip
    if linktype == LINKTYPE_RAW:
        return ip
    if linktype == LINKTYPE_LINUX_SLL:
        return struct.pack(">HHH8sH", 0, 772, 6, bytes(8), 0x0800 if ip[0] >> 4 == 4 else 0x86DD) + ip
    if linktype == LINKTYPE_LINUX_SLL2:
        return struct.pack(">HHIHBB8s", 0x0800 if ip[0] >> 4 == 4 else 0x86DD, 0, 1, 772, 0, 6, bytes(8)) + ip
    raise AssertionError(linktype)


# ------------------------------------------------------------------------------ file writers
def write_pcap(
    path: Path, frames: list[tuple[float, bytes]], linktype: int, endian: str = "<", nano: bool = False
) -> None:
    magic = 0xA1B23C4D if nano else 0xA1B2C3D4
    out = [struct.pack(endian + "IHHiIII", magic, 2, 4, 0, 0, 65535, linktype)]
    scale = 1_000_000_000 if nano else 1_000_000
    for t, data in frames:
        sec = int(t)
        frac = round((t - sec) * scale)
        out.append(struct.pack(endian + "IIII", sec, frac, len(data), len(data)) + data)
    path.write_bytes(b"".join(out))


def _pad(b: bytes) -> bytes:
    return b + bytes(-len(b) % 4)


def _block(endian: str, btype: int, body: bytes) -> bytes:
    body = _pad(body)
    length = 12 + len(body)
    return struct.pack(endian + "II", btype, length) + body + struct.pack(endian + "I", length)


def _option(endian: str, code: int, value: bytes) -> bytes:
    return struct.pack(endian + "HH", code, len(value)) + _pad(value)


def pcapng_section(
    endian: str, interfaces: list[tuple[int, int | None]], packets: list[tuple[int, float, bytes]]
) -> bytes:
    """One section: SHB, IDBs (linktype, if_tsresol or None) and EPBs (interface, time, frame)."""
    shb = _block(endian, 0x0A0D0D0A, struct.pack(endian + "IHHq", 0x1A2B3C4D, 1, 0, -1))
    out = [shb]
    resolutions = []
    for linktype, tsresol in interfaces:
        opts = b""
        if tsresol is not None:
            opts = _option(endian, 9, bytes([tsresol])) + _option(endian, 0, b"")
        out.append(_block(endian, 1, struct.pack(endian + "HHI", linktype, 0, 65535) + opts))
        resolutions.append(
            1e-6 if tsresol is None else (2.0 ** -(tsresol & 0x7F) if tsresol & 0x80 else 10.0**-tsresol)
        )
    for iface, t, data in packets:
        ticks = round(t / resolutions[iface])
        body = struct.pack(endian + "IIIII", iface, ticks >> 32, ticks & 0xFFFFFFFF, len(data), len(data)) + data
        out.append(_block(endian, 6, body))
    return b"".join(out)


PAYLOADS = [bytes([i]) * (10 + i) for i in range(5)]


# ------------------------------------------------------------------------------ tests
@pytest.mark.parametrize("endian", ["<", ">"])
@pytest.mark.parametrize("nano", [False, True])
@pytest.mark.parametrize(
    "linktype", [LINKTYPE_ETHERNET, LINKTYPE_NULL, LINKTYPE_LOOP, LINKTYPE_RAW, LINKTYPE_LINUX_SLL, LINKTYPE_LINUX_SLL2]
)
def test_pcap_variants(tmp_path: Path, endian: str, nano: bool, linktype: int) -> None:
    times = [1700000000.25 + i * 0.015625 for i in range(len(PAYLOADS))]
    frames = []
    for i, (t, p) in enumerate(zip(times, PAYLOADS, strict=True)):
        ip = ipv6_udp(p, with_hop_by_hop=i % 2 == 1) if i % 3 == 2 else ipv4_udp(p)
        frames.append((t, frame(linktype, ip, endian)))
    path = tmp_path / "x.pcap"
    write_pcap(path, frames, linktype, endian, nano)
    got = list(f1.read_capture(path))
    assert [p for _, p in got] == PAYLOADS
    assert [t for t, _ in got] == pytest.approx(times, abs=1e-6)


def test_pcap_skips_what_is_not_udp(tmp_path: Path) -> None:
    frames = [
        (1.0, ethernet(ipv4_udp(b"first"))),
        (2.0, ethernet(ipv4_udp(b"tcp!", proto=6))),
        (3.0, ethernet(ipv4_udp(b"fragment", frag=0x2000))),
        (4.0, bytes(12) + b"\x08\x06" + bytes(28)),  # ARP
        (5.0, ethernet(ipv4_udp(b"vlan"), vlan=True)),
        (6.0, ethernet(ipv4_udp(b"last"))[:30]),  # cut by the snap length
    ]
    path = tmp_path / "mixed.pcap"
    write_pcap(path, frames, LINKTYPE_ETHERNET)
    stats = CaptureStats()
    got = list(f1.read_capture(path, stats))
    assert [p for _, p in got] == [b"first", b"vlan"]
    assert stats.records == 6 and stats.udp == 2
    assert stats.skipped == {"not UDP": 1, "IPv4 fragment": 1, "not IP": 1, "truncated IPv4": 1}


def test_pcap_truncated_tail_is_reported(tmp_path: Path) -> None:
    path = tmp_path / "cut.pcap"
    write_pcap(path, [(1.0, ethernet(ipv4_udp(b"a" * 50))), (2.0, ethernet(ipv4_udp(b"b" * 50)))], LINKTYPE_ETHERNET)
    path.write_bytes(path.read_bytes()[:-10])
    stats = CaptureStats()
    assert [p for _, p in f1.read_capture(path, stats)] == [b"a" * 50]
    assert stats.truncated_tail


@pytest.mark.parametrize("endian", ["<", ">"])
def test_pcapng_sections_interfaces_and_resolutions(tmp_path: Path, endian: str) -> None:
    sec1 = pcapng_section(
        endian,
        [(LINKTYPE_ETHERNET, None), (LINKTYPE_LINUX_SLL, 9), (LINKTYPE_RAW, 0x80 | 20)],
        [
            (0, 10.5, frame(LINKTYPE_ETHERNET, ipv4_udp(b"eth-v4"))),
            (1, 11.25, frame(LINKTYPE_LINUX_SLL, ipv4_udp(b"sll"))),
            (2, 12.0, frame(LINKTYPE_RAW, ipv6_udp(b"raw-v6"))),
            (0, 13.0, frame(LINKTYPE_ETHERNET, ipv4_udp(b"tcp", proto=6))),
        ],
    )
    other = ">" if endian == "<" else "<"
    sec2 = pcapng_section(other, [(LINKTYPE_NULL, 6)], [(0, 20.0, frame(LINKTYPE_NULL, ipv4_udp(b"null"), other))])
    path = tmp_path / "x.pcapng"
    path.write_bytes(sec1 + sec2)
    stats = CaptureStats()
    got = list(f1.read_capture(path, stats))
    assert [p for _, p in got] == [b"eth-v4", b"sll", b"raw-v6", b"null"]
    assert [t for t, _ in got] == pytest.approx([10.5, 11.25, 12.0, 20.0], abs=1e-6)
    assert stats.skipped == {"not UDP": 1}


def test_pcapng_simple_packet_block_has_no_timestamp(tmp_path: Path) -> None:
    e = "<"
    data = pcapng_section(e, [(LINKTYPE_ETHERNET, None)], [])
    spb_frame = frame(LINKTYPE_ETHERNET, ipv4_udp(b"simple"))
    data += _block(e, 3, struct.pack(e + "I", len(spb_frame)) + spb_frame)
    path = tmp_path / "spb.pcapng"
    path.write_bytes(data)
    got = list(f1.read_capture(path))
    assert len(got) == 1 and got[0][1] == b"simple" and got[0][0] != got[0][0]  # NaN


def test_real_capture_rewritten_as_pcapng_reads_back_identically(tmp_path: Path) -> None:
    items = capture_items("f1-2024-fixtures.pcap")
    packets = [(0, t, frame(LINKTYPE_ETHERNET, ipv4_udp(p))) for t, p in items]
    path = tmp_path / "2024.pcapng"
    path.write_bytes(pcapng_section("<", [(LINKTYPE_ETHERNET, 9)], packets))
    got = list(f1.read_capture(path))
    assert [p for _, p in got] == [p for _, p in items]
    assert [t for t, _ in got] == pytest.approx([t for t, _ in items], abs=1e-6)
    arrays = f1.decode_capture(path)
    assert arrays.rejection_counts.as_dict() == {"wrong_size": 2}


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    payloads=st.lists(st.binary(min_size=0, max_size=300), max_size=8),
    big_endian=st.booleans(),
    ng=st.booleans(),
)
def test_written_captures_read_back(tmp_path: Path, payloads: list[bytes], big_endian: bool, ng: bool) -> None:
    endian = ">" if big_endian else "<"
    times = [1000.0 + i * 0.5 for i in range(len(payloads))]
    path = tmp_path / ("h.pcapng" if ng else "h.pcap")
    if ng:
        path.write_bytes(
            pcapng_section(
                endian,
                [(LINKTYPE_ETHERNET, None)],
                [(0, t, ethernet(ipv4_udp(p))) for t, p in zip(times, payloads, strict=True)],
            )
        )
    else:
        write_pcap(
            path, [(t, ethernet(ipv4_udp(p))) for t, p in zip(times, payloads, strict=True)], LINKTYPE_ETHERNET, endian
        )
    got = list(f1.read_capture(path))
    assert [p for _, p in got] == payloads
    assert [t for t, _ in got] == pytest.approx(times)


def test_not_a_capture(tmp_path: Path) -> None:
    bad = tmp_path / "notes.txt"
    bad.write_text("hello, not a capture")
    with pytest.raises(f1.CaptureError, match="is not a pcap or pcapng capture"):
        f1.read_capture(bad)
    empty = tmp_path / "empty.pcap"
    empty.write_bytes(b"")
    with pytest.raises(f1.CaptureError):
        f1.read_capture(empty)
    with pytest.raises(FileNotFoundError):
        f1.read_capture(tmp_path / "missing.pcap")
    with pytest.raises(f1.CaptureError, match="directory"):
        f1.read_capture(tmp_path)


def test_shared_capture_frame_counts() -> None:
    stats = CaptureStats()
    items = list(f1.read_capture(capture_path("f1-25-catalunya.pcap"), stats))
    assert len(items) == 11969 == stats.records == stats.udp
    assert not stats.truncated_tail
