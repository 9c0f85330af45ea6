"""Streaming decode/encode of single F1 UDP datagrams: ``decode`` never raises.

``decode`` finds the layout with one walk down a precomputed table indexed by the header's
first bytes (format low/high byte, then the packet id at its format-dependent offset) and the
datagram's size, and returns a :class:`Packet` that wraps the buffer without copying: decode
itself makes no numpy object and unpacks nothing. The numpy views (``Packet.data``,
``Packet.header``) are made on first use; header fields and scalar leaves (``packet[...]``) are
read straight from the buffer by a ``struct.Struct`` compiled per (layout, field) with the
field's offset as leading pad bytes, so a read is one dict lookup and one ``unpack_from``.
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
Reader = Callable[[Buffer], tuple]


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


def _leaf_reader(dt: np.dtype, offset: int) -> Reader | None:
    """``reader(buffer) -> (value,)`` for a scalar leaf at ``offset``; None for other dtypes.

    The offset is compiled into the format as pad bytes (``"<14xf"``), so the call takes the
    buffer alone: no offset argument to pass, no closure, no keyword partial.
    """
    pad = f"{offset}x" if offset else ""
    if dt.kind == "S":  # like numpy's 'S' fields: the bytes without their trailing NULs
        unpack = struct.Struct(f"<{pad}{dt.itemsize}s").unpack_from
        return lambda buf: (unpack(buf)[0].rstrip(b"\0"),)
    code = _STRUCT_CODES.get(f"{dt.kind}{dt.itemsize}")
    return struct.Struct(f"<{pad}{code}").unpack_from if code else None


class Layout:
    """One (packet format, packet id) layout: its dtype plus precomputed offsets for fast reads."""

    __slots__ = (
        "_containers",
        "cls",
        "dtype",
        "header_dtype",
        "name",
        "num_cars",
        "off_frame",
        "off_player",
        "off_session_time",
        "off_session_uid",
        "packet_format",
        "packet_id",
        "readers",
        "size",
        "to_python",
    )

    def __init__(self, packet_format: int, packet_id: int, dtype: np.dtype) -> None:
        self.packet_format = packet_format
        self.packet_id = packet_id
        self.name = spec.packet_name(packet_format, packet_id)
        self.num_cars = spec.num_cars(packet_format)  # length of this format's per-car arrays
        self.dtype = dtype
        self.size = dtype.itemsize
        self.header_dtype = dtype.fields["header"][0]
        self.to_python = converter(dtype)
        # key → reader for scalar leaves, filled on first use; the Packet class reads it directly
        self.readers: dict[Any, Reader] = {}
        self._containers: set[Any] = set()  # keys naming a struct or an array (read through numpy)
        hf = self.header_dtype.fields
        self.off_session_uid = hf["session_uid"][1]
        self.off_session_time = hf["session_time"][1]
        self.off_frame = hf["frame_identifier"][1]
        self.off_player = hf["player_car_index"][1]

    def reader(self, key: Any) -> Reader | None:
        """The cached reader of the scalar leaf named by ``key``; None if ``key`` names a container.

        ``key`` is a field name (header names work unqualified) or a tuple path such as
        ``("car_motion_data", 3, "world_position_x")``; KeyError/IndexError if there is no such field.
        """
        found = self.readers.get(key)
        if found is not None or key in self._containers:
            return found
        path = key if isinstance(key, tuple) else (key,)
        dt, offset = self.dtype, 0
        if path and isinstance(path[0], str) and path[0] not in dt.names:
            path = ("header", *path) if path[0] in self.header_dtype.names else path
        result: Reader | None = None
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
                result = _leaf_reader(dt, offset)
        except (KeyError, TypeError) as exc:
            raise KeyError(f"{self.name} ({self.packet_format}) has no field {key!r}") from exc
        if result is None:
            self._containers.add(key)
        else:
            self.readers[key] = result
        return result

    def __repr__(self) -> str:
        return f"Layout({self.packet_format}, {self.name}, {self.size} bytes)"


class Packet:
    """A decoded datagram: a view over its bytes, with numpy access on demand.

    Each layout has its own subclass (made by :func:`_packet_class`) that carries the layout, the
    format and packet id as class attributes and the header fields as fixed-offset properties,
    so an instance holds nothing but the buffer until numpy is asked for.
    """

    __slots__ = ("_data", "_header", "buffer")
    ok = True
    # set per layout by _packet_class: the class itself carries the layout and its offsets
    layout: Layout
    packet_format: int
    packet_id: int
    name: str

    # header fields (session_time, frame_identifier, session_uid, player_car_index) are
    # properties made per layout, reading the buffer at fixed offsets

    # numpy views
    @property
    def data(self) -> np.void:
        """The whole datagram as a numpy structured record over the buffer (zero-copy)."""
        try:
            return self._data
        except AttributeError:  # made on first use: decode itself stores one attribute
            self._data = np.frombuffer(self.buffer, self.layout.dtype, count=1)[0]
            return self._data

    @property
    def header(self) -> np.void:
        """The header as a numpy structured record over the buffer's first bytes (zero-copy)."""
        try:
            return self._header
        except AttributeError:
            try:
                self._header = self._data["header"]
            except AttributeError:  # no full view yet: map only the header
                self._header = np.frombuffer(self.buffer, self.layout.header_dtype, count=1)[0]
            return self._header

    def __getitem__(self, key: Any) -> Any:
        """``packet["car_motion_data", 3, "world_position_x"]``: scalar leaves via struct, else numpy.

        Per-layout subclasses replace this with a closure over the layout's reader cache (one
        dict lookup and one ``unpack_from``); this is their path for keys not cached yet.
        """
        reader = self.layout.reader(key)
        if reader is not None:
            return reader(self.buffer)[0]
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

    def field(code: str, offset: int) -> property:
        unpack = struct.Struct(f"<{offset}x{code}").unpack_from
        return property(lambda self: unpack(self.buffer)[0])

    readers, generic = lay.readers, Packet.__getitem__

    def __getitem__(self: Packet, key: Any) -> Any:
        try:
            return readers[key](self.buffer)[0]
        except (KeyError, TypeError):  # not cached yet, a container, or an unhashable key
            return generic(self, key)

    __getitem__.__doc__ = generic.__doc__
    return type(
        f"Packet{lay.packet_format}{lay.name.title().replace('_', '')}",
        (Packet,),
        {
            "__slots__": (),
            "__getitem__": __getitem__,
            "layout": lay,
            "packet_format": lay.packet_format,
            "packet_id": lay.packet_id,
            "name": lay.name,
            "session_time": field("f", lay.off_session_time),
            "frame_identifier": field("I", lay.off_frame),
            "session_uid": field("Q", lay.off_session_uid),
            "player_car_index": property(lambda self, _o=lay.off_player: self.buffer[_o]),
        },
    )


def _wrap(lay: Layout, buffer: Buffer) -> Packet:
    pkt = lay.cls()
    pkt.buffer = buffer
    return pkt


class FormatLayouts:
    """One packet format's header geometry and its layouts by packet id: what a decoder needs to
    sort datagrams of that format (batch.py groups whole captures by it)."""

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


_TABLES: dict[int, FormatLayouts] = {fmt: FormatLayouts(fmt) for fmt in FORMATS}


def format_layouts(packet_format: int) -> FormatLayouts | None:
    """The header geometry and layouts of a packet format, or None if it is not one we decode."""
    return _TABLES.get(packet_format)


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


def _fast_table() -> list:
    """``_FAST[d[0]][d[1]][d[5]][d[6]][len(d)]`` → the Packet class of a valid datagram ``d``.

    Bytes 0-1 are the format (little-endian u16), the packet id is byte 5 (2019-2022) or byte 6
    (2023+, after game_year), and the size must be the layout's. Every level is a list indexed by
    a byte (a miss is None, so the next index raises TypeError) except the last, a dict keyed by
    size (a miss raises KeyError). The level a format does not use (byte 6 for 2019-2022,
    byte 5, the packet version, for 2023+) repeats the same entry 256 times.
    """
    fast: list = [None] * 256
    for fmt, table in _TABLES.items():
        lo, hi = fmt & 0xFF, fmt >> 8
        if fast[lo] is None:
            fast[lo] = [None] * 256
        by_pid: list = [None] * 256
        for pid, lay in table.layouts.items():
            by_pid[pid] = {lay.size: lay.cls}
        if table.pid_offset == 5:
            fast[lo][hi] = [None if e is None else [e] * 256 for e in by_pid]
        elif table.pid_offset == 6:
            fast[lo][hi] = [by_pid] * 256
        else:  # pragma: no cover - a new header shape needs its own level
            raise AssertionError(f"packet id offset {table.pid_offset} of format {fmt}")
    return fast


_FAST = _fast_table()


def decode(datagram: Any) -> Packet | Rejection:
    """Decode one UDP payload; returns a :class:`Packet` or a :class:`Rejection`, never raises."""
    if type(datagram) is bytes:  # the hot path: a valid datagram straight off a socket
        try:
            cls = _FAST[datagram[0]][datagram[1]][datagram[5]][datagram[6]][len(datagram)]
        except (LookupError, TypeError):  # too short, unknown format/id, wrong size: say which
            return _decode_checked(datagram)
        pkt = cls()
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
        return _wrap(lay, datagram)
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
    entry = spec.FORMAT_TABLE[packet_format]
    header["game_major_version"], header["game_minor_version"] = entry.game_version
    header["packet_version"] = 1
    header["packet_id"] = int(packet_id)
    if "game_year" in lay.header_dtype.names and entry.game_year is not None:
        header["game_year"] = entry.game_year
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
