"""Batch decode: a whole capture → one structured numpy array per (packet format, packet id).

Datagrams are grouped by (format, packet id, size) with numpy on the concatenated bytes, and
each valid group becomes a single ``np.frombuffer`` over the joined payloads, so the per-datagram
Python work is a join, not a decode. Invalid datagrams are decoded one by one only to get the
:class:`Rejection` reason, and counted.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from operator import itemgetter
from pathlib import Path
from typing import Any

import numpy as np

from protocol.f1.capture import CaptureStats, read_capture
from protocol.f1.packet import Layout, Rejection, RejectionKind, decode, format_layouts, layout, packet_to_python
from protocol.f1.spec import PacketId

Key = tuple[int, int]


class RejectionCounter:
    """Counts rejected datagrams per kind and keeps a few reasons (for receive loops and reports)."""

    def __init__(self, keep: int = 20) -> None:
        self.counts: Counter[RejectionKind] = Counter()
        self.reasons: Counter[str] = Counter()
        self.keep = keep

    def add(self, rejection: Rejection) -> None:
        self.counts[rejection.kind] += 1
        if rejection.reason in self.reasons or len(self.reasons) < self.keep:
            self.reasons[rejection.reason] += 1

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def as_dict(self) -> dict[str, int]:
        return {k.value: n for k, n in self.counts.items()}


@dataclass
class CaptureArrays:
    """Columnar decode of a capture.

    ``packets[(fmt, pid)]`` is a structured array (n,) of whole datagrams (``["header"]`` and body
    fields), ``times[(fmt, pid)]`` the receive timestamps in seconds (NaN when unknown) and
    ``index[(fmt, pid)]`` each row's position in the input, so the input order can be rebuilt.
    """

    packets: dict[Key, np.ndarray] = field(default_factory=dict)
    times: dict[Key, np.ndarray] = field(default_factory=dict)
    index: dict[Key, np.ndarray] = field(default_factory=dict)
    rejections: list[tuple[int, Rejection]] = field(default_factory=list)
    rejection_counts: RejectionCounter = field(default_factory=RejectionCounter)
    total: int = 0
    capture_stats: CaptureStats | None = None

    @property
    def decoded(self) -> int:
        return sum(len(a) for a in self.packets.values())

    def keys(self) -> list[Key]:
        return sorted(self.packets)

    def __getitem__(self, key: Key | int | str) -> np.ndarray:
        """``arrays[(2025, 0)]``, or ``arrays[PacketId.MOTION]`` / ``arrays["motion"]`` for one format."""
        if isinstance(key, tuple):
            return self.packets[key]
        if isinstance(key, str):
            matches = [k for k in self.packets if layout(*k).name == key.lower()]
        else:
            matches = [k for k in self.packets if k[1] == int(key)]
        if len(matches) != 1:
            name = (
                key
                if isinstance(key, str)
                else PacketId(key).name.lower()
                if key in PacketId._value2member_map_
                else key
            )
            raise KeyError(f"{name}: {len(matches)} formats in this capture, index by (format, id)")
        return self.packets[matches[0]]

    def layout(self, key: Key) -> Layout:
        return layout(*key)

    def counts(self) -> dict[Key, int]:
        return {k: len(v) for k, v in sorted(self.packets.items())}

    def iter_dicts(self) -> Iterator[tuple[int, float, Layout, dict[str, Any]]]:
        """(input index, receive time, layout, to_dict()) in input order, for valid datagrams."""
        rows: list[tuple[int, float, Layout, dict[str, Any]]] = []
        for key, arr in self.packets.items():
            lay = layout(*key)
            items = arr.tolist()
            for i, t, item in zip(self.index[key].tolist(), self.times[key].tolist(), items, strict=True):
                rows.append((i, t, lay, packet_to_python(lay, item)))
        rows.sort(key=lambda r: r[0])
        return iter(rows)


_BYTES_LIKE = (bytes, bytearray, memoryview)
_HEAD = itemgetter(slice(0, 8))  # the first 8 bytes: format, versions and packet id of any header


def _split_input(source: Any, stats: CaptureStats) -> tuple[list[Any], np.ndarray]:
    if isinstance(source, (str, Path)):
        source = list(read_capture(source, stats))
    items = source if isinstance(source, (list, tuple)) else list(source)
    if not items:
        return [], np.zeros(0)
    if isinstance(items[0], tuple):
        return list(map(itemgetter(1), items)), np.fromiter(map(itemgetter(0), items), np.float64, len(items))
    return list(items), np.full(len(items), np.nan)


def decode_capture(source: str | Path | Iterable[bytes] | Iterable[tuple[float, bytes]]) -> CaptureArrays:
    """Decode a capture file (pcap/pcapng path) or datagrams / (timestamp, datagram) pairs."""
    stats = CaptureStats()
    payloads, times = _split_input(source, stats)
    out = CaptureArrays(total=len(payloads), capture_stats=stats if isinstance(source, (str, Path)) else None)
    if not payloads:
        return out
    n = len(payloads)
    originals = payloads
    try:
        sizes = np.fromiter(map(len, payloads), np.int64, n)
        heads = b"".join(map(_HEAD, payloads)) if sizes.min() >= 8 else None
    except TypeError:  # something in the input is not bytes-like: it is rejected, the rest decoded
        payloads = [d if isinstance(d, _BYTES_LIKE) else b"" for d in payloads]
        sizes = np.fromiter(map(len, payloads), np.int64, n)
        heads = None
    if heads is None:  # a few short datagrams: pad each head to 8 bytes
        heads = b"".join([bytes(d[:8]).ljust(8, b"\0") for d in payloads])
    head = np.frombuffer(heads, np.uint8).reshape(n, 8)
    fmt = head[:, 0].astype(np.int64) | (head[:, 1].astype(np.int64) << 8)
    valid = np.zeros(n, bool)
    groups: dict[Key, np.ndarray] = {}
    for f in np.unique(fmt).tolist():
        table = format_layouts(f)
        if table is None:
            continue
        rows = np.flatnonzero(fmt == f)
        pid = head[rows, table.pid_offset].astype(np.int64)
        for p in np.unique(pid).tolist():
            lay = table.layouts.get(p)
            if lay is None:
                continue
            sel = rows[(pid == p) & (sizes[rows] == lay.size)]
            if len(sel):
                valid[sel] = True
                groups[(f, p)] = sel
    for key, sel in groups.items():
        lay = layout(*key)
        rows = itemgetter(*sel.tolist())(payloads) if len(sel) > 1 else (payloads[int(sel[0])],)
        joined = b"".join(rows)
        out.packets[key] = np.frombuffer(joined, lay.dtype)
        out.times[key] = times[sel]
        out.index[key] = sel
    for i in np.flatnonzero(~valid).tolist():
        rej = decode(originals[i])
        if isinstance(rej, Rejection):
            out.rejections.append((i, rej))
            out.rejection_counts.add(rej)
    return out
