"""Streaming decode/encode of single F1 UDP datagrams: ``decode`` never raises.

``decode`` reads the format and packet id from the header, checks the size against the layout
and returns a :class:`Packet` that wraps the buffer without copying. The numpy structured view
(``Packet.data``) is made on first use; the header fields and any scalar leaf (``packet[...]``)
are read straight from the buffer with precompiled ``struct`` unpackers at the dtype's offsets.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

import numpy as np

from protocol.f1 import spec
from protocol.f1.convert import converter
from protocol.f1.spec import FORMATS, PacketId

Buffer = bytes | bytearray | memoryview


class RejectionKind(StrEnum):
    """Why a datagram was not decoded."""

    NOT_BYTES = "not_bytes"
    TOO_SHORT = "too_short"
    UNKNOWN_FORMAT = "unknown_format"
    UNKNOWN_PACKET_ID = "unknown_packet_id"
    WRONG_SIZE = "wrong_size"


@dataclass(frozen=True, slots=True)
class Rejection:
    """A datagram that is not a valid F1 packet, with the reason in words."""

    kind: RejectionKind
    reason: str
    size: int
    packet_format: int | None = None
    packet_id: int | None = None

    ok = False

    def __str__(self) -> str:
        return f"{self.kind.value}: {self.reason}"


_STRUCT_CODES = {"u1": "B", "i1": "b", "u2": "H", "i2": "h", "u4": "I", "i4": "i", "u8": "Q", "i8": "q"}
_STRUCT_CODES.update({"f4": "f", "f8": "d", "b1": "?"})


def _leaf_struct(dt: np.dtype) -> struct.Struct | None:
    if dt.kind == "S":
        return struct.Struct(f"<{dt.itemsize}s")
    code = _STRUCT_CODES.get(f"{dt.kind}{dt.itemsize}")
    return struct.Struct("<" + code) if code else None


def _chars_reader(unpack: Callable[..., tuple]) -> Callable[[Buffer, int], tuple]:
    """Like numpy's 'S' fields: the bytes without their trailing NULs."""
    return lambda buf, offset: (unpack(buf, offset)[0].rstrip(b"\0"),)


class Layout:
    """One (packet format, packet id) layout: its dtype plus precomputed offsets for fast reads."""

    __slots__ = (
        "_accessors",
        "cls",
        "dtype",
        "header_dtype",
        "name",
        "off_frame",
        "off_player",
        "off_session_time",
        "off_session_uid",
        "packet_format",
        "packet_id",
        "size",
        "to_python",
    )

    def __init__(self, packet_format: int, packet_id: int, dtype: np.dtype) -> None:
        self.packet_format = packet_format
        self.packet_id = packet_id
        self.name = PacketId(packet_id).name.lower()
        self.dtype = dtype
        self.size = dtype.itemsize
        self.header_dtype = dtype.fields["header"][0]
        self.to_python = converter(dtype)
        self._accessors: dict[Any, tuple[Callable[[Buffer, int], tuple], int] | None] = {}
        hf = self.header_dtype.fields
        self.off_session_uid = hf["session_uid"][1]
        self.off_session_time = hf["session_time"][1]
        self.off_frame = hf["frame_identifier"][1]
        self.off_player = hf["player_car_index"][1]

    def accessor(self, key: Any) -> tuple[Callable[[Buffer, int], tuple], int] | None:
        """(unpack_from, offset) for a scalar leaf named by ``key``; None if not a scalar leaf."""
        try:
            return self._accessors[key]
        except KeyError:
            pass
        path = key if isinstance(key, tuple) else (key,)
        dt, offset = self.dtype, 0
        if path and isinstance(path[0], str) and path[0] not in dt.names:
            path = ("header", *path) if path[0] in self.header_dtype.names else path
        result: tuple[Callable[[Buffer, int], tuple], int] | None = None
        try:
            for part in path:
                if isinstance(part, str):
                    sub, off = dt.fields[part][:2]
                    offset += off
                    dt = sub
                else:
                    if dt.subdtype is None:
                        raise KeyError(part)
                    base, shape = dt.subdtype
                    index = int(part)
                    if not 0 <= index < shape[0]:
                        raise IndexError(f"index {index} out of range 0..{shape[0] - 1}")
                    stride = base.itemsize * int(np.prod(shape[1:], dtype=np.int64))
                    offset += index * stride
                    dt = np.dtype((base, shape[1:])) if len(shape) > 1 else base
            if dt.names is None and dt.subdtype is None:
                s = _leaf_struct(dt)
                if s is not None:  # (reader, offset): a tuple call beats a keyword partial
                    result = (_chars_reader(s.unpack_from) if dt.kind == "S" else s.unpack_from, offset)
        except (KeyError, TypeError) as exc:
            raise KeyError(f"{self.name} ({self.packet_format}) has no field {key!r}") from exc
        self._accessors[key] = result
        return result

    def __repr__(self) -> str:
        return f"Layout({self.packet_format}, {self.name}, {self.size} bytes)"


class Packet:
    """A decoded datagram: a view over its bytes, with numpy access on demand."""

    __slots__ = ("_data", "buffer")
    ok = True
    # set per layout by _packet_class: the class itself carries the layout and its offsets
    layout: Layout
    packet_format: int
    packet_id: int
    name: str
    _acc: dict

    def __new__(cls, lay: Layout, buffer: Buffer) -> Packet:
        pkt = _new_object(lay.cls)
        pkt.buffer = buffer
        return pkt

    # header fields (session_time, frame_identifier, session_uid, player_car_index) are
    # properties made per layout, reading the buffer at fixed offsets

    # numpy views
    @property
    def data(self) -> np.void:
        """The whole datagram as a numpy structured record over the buffer (zero-copy)."""
        try:
            return self._data
        except AttributeError:  # made on first use: decode itself stays a few attribute stores
            self._data = np.frombuffer(self.buffer, self.layout.dtype, count=1)[0]
            return self._data

    @property
    def header(self) -> np.void:
        return self.data["header"]

    def __getitem__(self, key: Any) -> Any:
        """``packet["car_motion_data", 3, "world_position_x"]``: scalar leaves via struct, else numpy."""
        acc = self._acc.get(key) or self.layout.accessor(key)
        if acc is not None:
            return acc[0](self.buffer, acc[1])[0]
        value: Any = self.data
        path = key if isinstance(key, tuple) else (key,)
        if isinstance(path[0], str) and path[0] not in self.layout.dtype.names:
            value = value["header"]
        for part in path:
            value = value[part]
        return value

    def to_dict(self) -> dict[str, Any]:
        """Official snake_case names; arrays as lists, char arrays as str, raw values."""
        return packet_to_python(self.layout, self.data.item())

    def __bytes__(self) -> bytes:
        return bytes(self.buffer)

    def __repr__(self) -> str:
        return (
            f"Packet({self.packet_format}, {self.name}, session_time={self.session_time:.3f}, "
            f"frame={self.frame_identifier})"
        )


def _packet_class(lay: Layout) -> type[Packet]:
    """A Packet subclass for one layout, with the header reads compiled to fixed offsets."""

    def reader(unpack: Any, offset: int) -> property:
        return property(lambda self: unpack(self.buffer, offset)[0])

    return type(
        f"Packet{lay.packet_format}{lay.name.title().replace('_', '')}",
        (Packet,),
        {
            "__slots__": (),
            "layout": lay,
            "packet_format": lay.packet_format,
            "packet_id": lay.packet_id,
            "name": lay.name,
            "_acc": lay._accessors,
            "session_time": reader(_F32, lay.off_session_time),
            "frame_identifier": reader(_U32, lay.off_frame),
            "session_uid": reader(_U64, lay.off_session_uid),
            "player_car_index": property(lambda self, _o=lay.off_player: self.buffer[_o]),
        },
    )


class _Table:
    __slots__ = ("header_size", "layouts", "packet_format", "pid_offset")

    def __init__(self, fmt: int) -> None:
        hdt = spec.header_dtype(fmt)
        self.packet_format = fmt
        self.pid_offset = hdt.fields["packet_id"][1]
        self.header_size = hdt.itemsize
        self.layouts: dict[int, Layout] = {}
        for pid in spec.packet_ids(fmt):
            lay = Layout(fmt, int(pid), spec.packet_dtype(fmt, pid))
            lay.cls = _packet_class(lay)
            self.layouts[int(pid)] = lay


_F32 = struct.Struct("<f").unpack_from
_U32 = struct.Struct("<I").unpack_from
_U64 = struct.Struct("<Q").unpack_from
_TABLES: dict[int, _Table] = {fmt: _Table(fmt) for fmt in FORMATS}


def layout(packet_format: int, packet_id: int) -> Layout:
    """The layout of a packet type; KeyError if that format has no such packet."""
    table = _TABLES.get(packet_format)
    if table is None or packet_id not in table.layouts:
        raise KeyError(f"no layout for packet format {packet_format}, packet id {packet_id}")
    return table.layouts[packet_id]


def layouts() -> list[Layout]:
    return [lay for table in _TABLES.values() for lay in table.layouts.values()]


def packet_to_python(lay: Layout, item: tuple) -> dict[str, Any]:
    """Turn ``record.item()`` of a packet into a dict; the event union shows only its live member."""
    out = lay.to_python(item)
    if lay.packet_id == PacketId.EVENT:
        code = out["event_string_code"]
        member = spec.event_members(lay.packet_format).get(code)
        details: dict[str, Any] = {}
        if member is not None:
            name, dt = member
            union = item[lay.dtype.names.index("event_details")]
            members = lay.dtype.fields["event_details"][0].names
            details = {name: converter(dt)(union[members.index(name)])}
        out["event_details"] = details
    return out


def _reject(kind: RejectionKind, reason: str, size: int, fmt: int | None = None, pid: int | None = None):
    return Rejection(kind, reason, size, fmt, pid)


# format → (offset of packet_id, 256 slots indexed by packet id): a list index beats dict.get
_FAST: dict[int, tuple[int, list[Layout | None]]] = {
    f: (t.pid_offset, [t.layouts.get(i) for i in range(256)]) for f, t in _TABLES.items()
}
_new_object = object.__new__


def decode(datagram: Any) -> Packet | Rejection:
    """Decode one UDP payload; returns a :class:`Packet` or a :class:`Rejection`, never raises."""
    if type(datagram) is bytes:  # the hot path: a valid datagram straight off a socket
        n = len(datagram)
        if n > 28:
            entry = _FAST.get(datagram[0] | (datagram[1] << 8))
            if entry is not None:
                lay = entry[1][datagram[entry[0]]]
                if lay is not None and lay.size == n:
                    pkt = _new_object(lay.cls)
                    pkt.buffer = datagram
                    return pkt
    return _decode_checked(datagram)


def _decode_checked(datagram: Any) -> Packet | Rejection:
    try:
        if type(datagram) is not bytes and type(datagram) is not bytearray:
            datagram = _as_bytes_view(datagram)
            if datagram is None:
                return _reject(RejectionKind.NOT_BYTES, "datagram is not a bytes-like object", 0)
        n = len(datagram)
        if n < 2:
            return _reject(RejectionKind.TOO_SHORT, f"{n} bytes is shorter than any F1 packet header", n)
        fmt = datagram[0] | (datagram[1] << 8)
        table = _TABLES.get(fmt)
        if table is None:
            return _reject(
                RejectionKind.UNKNOWN_FORMAT,
                f"packet format {fmt} is not one of {', '.join(map(str, FORMATS))}",
                n,
                fmt,
            )
        if n < table.header_size:
            return _reject(
                RejectionKind.TOO_SHORT,
                f"{n} bytes is shorter than the {table.header_size}-byte {fmt} header",
                n,
                fmt,
            )
        pid = datagram[table.pid_offset]
        lay = table.layouts.get(pid)
        if lay is None:
            return _reject(
                RejectionKind.UNKNOWN_PACKET_ID, f"packet id {pid} does not exist in format {fmt}", n, fmt, pid
            )
        if n != lay.size:
            what = "truncated" if n < lay.size else "too long"
            return _reject(
                RejectionKind.WRONG_SIZE,
                f"{lay.name} packet ({fmt}) must be {lay.size} bytes, got {n} ({what})",
                n,
                fmt,
                pid,
            )
        return Packet(lay, datagram)
    except Exception as exc:  # never let a malformed datagram escape into a receive loop
        return _reject(RejectionKind.NOT_BYTES, f"undecodable datagram: {exc}", 0)


def _as_bytes_view(obj: Any) -> memoryview | None:
    try:
        view = memoryview(obj)
    except TypeError:
        return None
    if view.format == "B" and view.ndim == 1 and view.c_contiguous:
        return view
    if view.c_contiguous:
        return view.cast("B")
    return memoryview(view.tobytes())


def new_packet(packet_format: int, packet_id: int) -> np.void:
    """A zeroed, writable record of that packet type with the header filled in."""
    lay = layout(packet_format, int(packet_id))
    rec = np.zeros(1, lay.dtype)[0]
    header = rec["header"]
    header["packet_format"] = packet_format
    major, minor = spec.GAME_VERSION[packet_format]
    header["game_major_version"] = major
    header["game_minor_version"] = minor
    header["packet_version"] = 1
    header["packet_id"] = int(packet_id)
    if "game_year" in lay.header_dtype.names:
        header["game_year"] = packet_format % 100
    if "secondary_player_car_index" in lay.header_dtype.names:
        header["secondary_player_car_index"] = 255
    return rec


def encode(record: Any) -> bytes:
    """The datagram bytes of a record made by :func:`new_packet` (or a decoded Packet)."""
    if isinstance(record, Packet):
        return bytes(record.buffer)
    if isinstance(record, np.ndarray):
        if record.size != 1:
            raise ValueError(f"encode takes one record, got an array of {record.size}")
        record = record.reshape(-1)[0]
    if not isinstance(record, np.void) or record.dtype.names is None or "header" not in record.dtype.names:
        raise TypeError("encode expects a record made by protocol.f1.new_packet")
    header = record["header"]
    lay = layout(int(header["packet_format"]), int(header["packet_id"]))
    if record.dtype != lay.dtype:
        raise ValueError(f"record's dtype does not match the {lay.packet_format} {lay.name} layout")
    return record.tobytes()
