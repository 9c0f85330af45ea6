"""Session recordings as MCAP files that Foxglove and the ``mcap`` tools open.

Channels (``<car>`` is the car id)::

    /deepracing/<car>/frame          foxglove.CompressedImage (jpeg) or foxglove.RawImage (raw)
    /deepracing/<car>/frame/meta     FrameMeta JSON (jsonschema) — frame id, capture time, session time
    /deepracing/<car>/telemetry/raw  deepracing.RawDatagram (protobuf: receive_time_ns, payload) — the game's bytes
    /deepracing/<car>/telemetry      Telemetry JSON (jsonschema)
    /deepracing/<car>/command        Command JSON (jsonschema)

The log time of every message is the agent's ``time.monotonic_ns`` (frames: capture time,
datagrams: receive time), so frames and telemetry share one clock.

Why it is built this way: the writer runs in its own thread behind a bounded queue so capture
never waits for the disk (a full queue drops and counts, per channel); chunks are small and
closed at least every ``flush_interval_s`` and flushed to the OS, so a recording cut short by
``kill -9`` is readable up to its last complete chunk. :func:`open_recording` reads linearly
and stops quietly at a torn tail, so it reads such files as well as complete ones.

mcap, protobuf and cv2 are imported lazily: ``import protocol.recording`` stays cheap.
"""

from __future__ import annotations

import functools
import json
import os
import queue
import struct
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from protocol.messages import Command, FrameMeta, Telemetry

RECORDING_PROFILE = "deepracing"
METADATA_NAME = "deepracing"
STATS_METADATA_NAME = "deepracing.stats"
FORMAT_VERSION = "1"

_FRAME, _DATAGRAM, _TELEMETRY, _COMMAND = "frame", "telemetry/raw", "telemetry", "command"
CHANNELS = (_FRAME, _DATAGRAM, _TELEMETRY, _COMMAND)
_STOP = object()


def topic(car_id: str, channel: str) -> str:
    """MCAP topic of one channel: ``/deepracing/<car>/<channel>``."""
    return f"/deepracing/{car_id}/{channel}"


@functools.cache
def _datagram_class() -> Any:
    """A tiny protobuf message ``deepracing.RawDatagram`` built at run time (no generated code)."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    fdp = descriptor_pb2.FileDescriptorProto(
        name="deepracing/raw_datagram.proto", package="deepracing", syntax="proto3"
    )
    msg = fdp.message_type.add(name="RawDatagram")
    f = descriptor_pb2.FieldDescriptorProto
    msg.field.add(name="receive_time_ns", number=1, type=f.TYPE_UINT64, label=f.LABEL_OPTIONAL)
    msg.field.add(name="payload", number=2, type=f.TYPE_BYTES, label=f.LABEL_OPTIONAL)
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fdp)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName("deepracing.RawDatagram"))


def _json_schema(model: type) -> bytes:
    return json.dumps(model.model_json_schema()).encode()


@dataclass
class ChannelStats:
    written: int = 0
    dropped: int = 0


@dataclass
class RecordingStats:
    """What reached the file and what the bounded queue dropped, per channel."""

    channels: dict[str, ChannelStats] = field(default_factory=lambda: {c: ChannelStats() for c in CHANNELS})

    def __getitem__(self, channel: str) -> ChannelStats:
        return self.channels[channel]

    @property
    def dropped(self) -> int:
        return sum(c.dropped for c in self.channels.values())

    @property
    def written(self) -> int:
        return sum(c.written for c in self.channels.values())

    def as_dict(self) -> dict[str, dict[str, int]]:
        return {k: {"written": v.written, "dropped": v.dropped} for k, v in self.channels.items()}


class RecordingWriter:
    """Write one session to an MCAP file from any thread; the file work happens in a writer thread.

    ``write_*`` never block: when the queue is full the message is dropped and counted in
    :attr:`stats`. Objects handed in must not be mutated afterwards (they are serialised later).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        car_id: str = "0",
        metadata: dict[str, str] | None = None,
        max_queue: int = 8192,
        chunk_size: int = 256 * 1024,
        flush_interval_s: float = 0.25,
        compression: str = "zstd",
    ):
        from mcap.writer import CompressionType, Writer
        from mcap_protobuf.schema import register_schema

        self.path = Path(path)
        self.car_id = car_id
        self.stats = RecordingStats()
        self.error: BaseException | None = None
        self._flush_interval_s = flush_interval_s
        self._queue: queue.Queue = queue.Queue(maxsize=max_queue)
        self._closed = False
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        if compression not in comp:
            raise ValueError(f"compression {compression!r} is not one of {sorted(comp)}")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        self._mcap = Writer(self._file, chunk_size=chunk_size, compression=comp[compression])
        self._mcap.start(profile=RECORDING_PROFILE, library="deepracing")
        meta = {"format_version": FORMAT_VERSION, "car_id": car_id, **(metadata or {})}
        self._mcap.add_metadata(METADATA_NAME, {str(k): str(v) for k, v in meta.items()})

        from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
        from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

        self._CompressedImage, self._RawImage, self._Datagram = CompressedImage, RawImage, _datagram_class()
        w = self._mcap
        self._register_schema = register_schema
        self._frame_channels: dict[str, int] = {}
        self._ch = {
            "meta": w.register_channel(
                topic(car_id, "frame/meta"),
                "json",
                w.register_schema("deepracing.FrameMeta", "jsonschema", _json_schema(FrameMeta)),
            ),
            _DATAGRAM: w.register_channel(topic(car_id, _DATAGRAM), "protobuf", register_schema(w, self._Datagram)),
            _TELEMETRY: w.register_channel(
                topic(car_id, _TELEMETRY),
                "json",
                w.register_schema("deepracing.Telemetry", "jsonschema", _json_schema(Telemetry)),
            ),
            _COMMAND: w.register_channel(
                topic(car_id, _COMMAND),
                "json",
                w.register_schema("deepracing.Command", "jsonschema", _json_schema(Command)),
            ),
        }
        self._seq = dict.fromkeys(CHANNELS, 0)
        self._file.flush()
        self._thread = threading.Thread(target=self._run, name="recording-writer", daemon=True)
        self._thread.start()

    # ---- producer side (any thread, never blocks) ----
    def _put(self, channel: str, item: tuple) -> bool:
        if self._closed or self.error is not None:
            self.stats[channel].dropped += 1
            return False
        try:
            self._queue.put_nowait(item)
            return True
        except queue.Full:
            self.stats[channel].dropped += 1
            return False

    def write_frame(self, meta: FrameMeta, data: bytes | bytearray | memoryview | np.ndarray) -> bool:
        """A frame: raw pixels of ``meta``'s shape, or a JPEG file when ``meta.encoding == 'jpeg'``."""
        if isinstance(data, np.ndarray):
            data = np.ascontiguousarray(data, dtype=np.uint8).tobytes()
        elif not isinstance(data, bytes):
            data = bytes(data)
        if meta.encoding == "raw" and len(data) != meta.width * meta.height * meta.channels:
            raise ValueError(
                f"raw frame of {meta.width}x{meta.height}x{meta.channels} needs that many bytes, got {len(data)}"
            )
        return self._put(_FRAME, (_FRAME, meta, data))

    def write_datagram(self, receive_time_ns: int, payload: bytes | bytearray | memoryview) -> bool:
        """One raw game UDP datagram as received, stamped with the agent clock."""
        return self._put(_DATAGRAM, (_DATAGRAM, int(receive_time_ns), bytes(payload)))

    def write_telemetry(self, t: Telemetry) -> bool:
        return self._put(_TELEMETRY, (_TELEMETRY, t))

    def write_command(self, c: Command, log_time_ns: int | None = None) -> bool:
        """A joystick command; logged at ``log_time_ns`` (default: now, agent clock)."""
        return self._put(_COMMAND, (_COMMAND, c, time.monotonic_ns() if log_time_ns is None else log_time_ns))

    @property
    def queue_depth(self) -> int:
        return self._queue.qsize()

    # ---- writer thread ----
    def _next_seq(self, channel: str) -> int:
        s = self._seq[channel]
        self._seq[channel] = (s + 1) & 0xFFFFFFFF
        return s

    def _write(self, item: tuple) -> None:
        kind = item[0]
        w = self._mcap
        if kind == _FRAME:
            _, meta, data = item
            t = meta.capture_time_ns
            seq = self._next_seq(_FRAME)
            w.add_message(self._ch["meta"], t, meta.model_dump_json().encode(), t, seq)
            ts_sec, ts_ns = divmod(t, 1_000_000_000)
            channel = self._frame_channel(meta.encoding)
            if meta.encoding == "jpeg":
                msg = self._CompressedImage(data=data, format="jpeg", frame_id="camera")
            else:
                msg = self._RawImage(
                    width=meta.width,
                    height=meta.height,
                    encoding=meta.pixel_format,
                    step=meta.width * meta.channels,
                    data=data,
                    frame_id="camera",
                )
            msg.timestamp.seconds, msg.timestamp.nanos = ts_sec, ts_ns
            w.add_message(channel, t, msg.SerializeToString(), t, seq)
        elif kind == _DATAGRAM:
            _, t, payload = item
            msg = self._Datagram(receive_time_ns=t, payload=payload)
            w.add_message(self._ch[_DATAGRAM], t, msg.SerializeToString(), t, self._next_seq(kind))
        elif kind == _TELEMETRY:
            tel = item[1]
            w.add_message(
                self._ch[kind], tel.receive_time_ns, tel.to_bytes(), tel.receive_time_ns, self._next_seq(kind)
            )
        elif kind == _COMMAND:
            _, cmd, t = item
            w.add_message(self._ch[kind], t, cmd.to_bytes(), cmd.publish_time_ns or t, self._next_seq(kind))
        self.stats[kind].written += 1

    def _frame_channel(self, encoding: str) -> int:
        """The frame channel of one encoding, registered on first use.

        A topic with two schemas would confuse viewers, so the first encoding seen owns
        /frame and the other one, if a session ever mixes them, goes to /frame/<encoding>.
        """
        ch = self._frame_channels.get(encoding)
        if ch is None:
            cls = self._CompressedImage if encoding == "jpeg" else self._RawImage
            name = topic(self.car_id, _FRAME if not self._frame_channels else f"frame/{encoding}")
            ch = self._mcap.register_channel(name, "protobuf", self._register_schema(self._mcap, cls))
            self._frame_channels[encoding] = ch
        return ch

    def _finalize_chunk(self) -> None:
        """Close the open chunk and hand it to the OS so a crash loses at most this interval
        (``Writer.flush``, mcap ≥ 1.5: ends the chunk in progress, writes it and flushes the file)."""
        self._mcap.flush()

    def _run(self) -> None:
        last_flush = time.monotonic()
        get = self._queue.get
        interval = self._flush_interval_s
        while True:
            try:
                item = get(timeout=interval)
            except queue.Empty:
                item = None
            try:
                while item is not None and item is not _STOP:
                    self._write(item)
                    now = time.monotonic()
                    if now - last_flush >= interval:  # also under a queue that never empties
                        self._finalize_chunk()
                        last_flush = now
                    try:
                        item = self._queue.get_nowait()
                    except queue.Empty:
                        item = None
                now = time.monotonic()
                if now - last_flush >= interval:
                    self._finalize_chunk()
                    last_flush = now
            except BaseException as exc:  # disk full, closed file: remember, stop writing, count the rest as dropped
                self.error = exc
                if item is not None and item is not _STOP:
                    self.stats[item[0]].dropped += 1
                self._drain_as_dropped()
                return
            if item is _STOP:
                return

    def _drain_as_dropped(self) -> None:
        while True:
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                return
            if item is not _STOP:
                self.stats[item[0]].dropped += 1

    def close(self) -> RecordingStats:
        """Write everything queued, the stats, the summary and the footer; returns the stats."""
        if self._closed:
            return self.stats
        self._closed = True
        self._queue.put(_STOP)
        self._thread.join()
        try:
            if self.error is None:
                self._mcap.add_metadata(
                    STATS_METADATA_NAME,
                    {f"{ch}.{k}": str(v) for ch, d in self.stats.as_dict().items() for k, v in d.items()},
                )
                self._mcap.finish()
        finally:
            self._file.close()
        if self.error is not None:
            raise OSError(f"recording {self.path} failed: {self.error}") from self.error
        return self.stats

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ---------------------------------------------------------------------------------------------
# reading


@dataclass(frozen=True, slots=True)
class RecordedMessage:
    topic: str
    channel: str  # the part after /deepracing/<car>/
    log_time_ns: int
    sequence: int
    data: bytes
    schema_name: str


class RecordingError(ValueError):
    """A file that is not a readable MCAP recording; the message says why."""


def check_mcap(path: str | os.PathLike[str]) -> Path:
    """FileNotFoundError / RecordingError unless ``path`` is an MCAP file (its magic); cheap, for up-front checks."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"no recording at {p}")
    with open(p, "rb") as f:
        if f.read(8) != b"\x89MCAP0\r\n":
            raise RecordingError(f"{p} is not an MCAP file (bad magic)")
    return p


class Recording:
    """A recording opened for reading. Every iterator is a fresh linear pass over the file.

    Tolerant: a file without summary/footer (killed writer) reads up to its last complete chunk;
    :attr:`complete` tells whether the footer was reached on the last pass.
    """

    def __init__(self, path: str | os.PathLike[str]):
        self.path = check_mcap(path)
        self.complete: bool | None = None
        self.metadata: dict[str, str] = {}
        self.stats: dict[str, str] = {}
        for name, data in self._metadata_records():
            if name == METADATA_NAME:
                self.metadata.update(data)
            elif name == STATS_METADATA_NAME:
                self.stats.update(data)
        self.car_id = self.metadata.get("car_id", "0")

    def _records(self, emit_chunks: bool = False) -> Iterator[Any]:
        from mcap.stream_reader import StreamReader

        with open(self.path, "rb") as f:
            reader = StreamReader(f, emit_chunks=emit_chunks, record_size_limit=1 << 30)
            records = reader.records
            self.complete = False
            while True:
                try:
                    record = next(records)
                except StopIteration:
                    self.complete = True
                    return
                except OSError:
                    raise
                except Exception:  # a torn tail: truncated record, half a chunk, bad compression
                    return
                yield record

    def _metadata_records(self) -> Iterator[tuple[str, dict[str, str]]]:
        from mcap.records import Metadata

        for record in self._records(emit_chunks=True):
            if isinstance(record, Metadata):
                yield record.name, dict(record.metadata)

    def messages(self, channels: tuple[str, ...] | None = None) -> Iterator[RecordedMessage]:
        """Messages in file order (which is log-time order per channel), optionally only some channels."""
        from mcap.records import Channel, Message, Schema

        schemas: dict[int, str] = {}
        chans: dict[int, tuple[str, str, str]] = {}
        for record in self._records():
            if isinstance(record, Message):
                ch = chans.get(record.channel_id)
                if ch is None or (channels is not None and ch[1] not in channels):
                    continue
                yield RecordedMessage(ch[0], ch[1], record.log_time, record.sequence, record.data, ch[2])
            elif isinstance(record, Schema):
                schemas[record.id] = record.name
            elif isinstance(record, Channel):
                parts = record.topic.split("/", 3)  # "", "deepracing", car, channel
                short = parts[3] if len(parts) == 4 and parts[1] == "deepracing" else record.topic
                chans[record.id] = (record.topic, short, schemas.get(record.schema_id, ""))

    def frames(self) -> Iterator[tuple[FrameMeta, np.ndarray]]:
        """(meta, RGB uint8 H×W×3) for every frame, in capture order."""
        for meta, data in self.encoded_frames():
            yield meta, decode_image(meta, data)

    def encoded_frames(self) -> Iterator[tuple[FrameMeta, bytes]]:
        """(meta, the stored bytes: raw pixels or JPEG) without decoding the image."""
        for kind, _t, value in self.events(("frame",)):
            if kind == "frame":
                yield value

    def events(
        self, kinds: tuple[str, ...] = ("frame", "datagram", "telemetry", "command")
    ) -> Iterator[tuple[str, int, Any]]:
        """Everything in file order as (kind, log_time_ns, value): ``frame`` → (FrameMeta, bytes),
        ``datagram`` → payload bytes, ``telemetry`` → Telemetry, ``command`` → Command."""
        from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
        from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

        wanted: list[str] = []
        if "frame" in kinds:
            wanted += ["frame", "frame/meta", "frame/raw", "frame/jpeg"]
        if "datagram" in kinds:
            wanted.append(_DATAGRAM)
        wanted += [k for k in (_TELEMETRY, _COMMAND) if k in kinds]
        dgram = _datagram_class()
        pending: FrameMeta | None = None
        for m in self.messages(tuple(wanted)):
            ch = m.channel
            if ch == "frame/meta":
                pending = FrameMeta.model_validate_json(m.data)
            elif ch.startswith("frame"):
                img = (CompressedImage if m.schema_name == "foxglove.CompressedImage" else RawImage).FromString(m.data)
                t = img.timestamp.seconds * 1_000_000_000 + img.timestamp.nanos
                if pending is not None and pending.capture_time_ns == t:
                    meta = pending
                else:  # no meta record (a file written by another tool): rebuild what the image says
                    meta = _meta_from_image(img, m, self.car_id, t)
                pending = None
                yield "frame", m.log_time_ns, (meta, bytes(img.data))
            elif ch == _DATAGRAM:
                yield "datagram", m.log_time_ns, bytes(dgram.FromString(m.data).payload)
            elif ch == _TELEMETRY:
                yield "telemetry", m.log_time_ns, Telemetry.model_validate_json(m.data)
            elif ch == _COMMAND:
                yield "command", m.log_time_ns, Command.model_validate_json(m.data)

    def datagrams(self) -> Iterator[tuple[int, bytes]]:
        """(receive_time_ns, raw game datagram) in receive order."""
        cls = _datagram_class()
        for m in self.messages((_DATAGRAM,)):
            d = cls.FromString(m.data)
            yield int(d.receive_time_ns), bytes(d.payload)

    def telemetry(self) -> Iterator[Telemetry]:
        for m in self.messages((_TELEMETRY,)):
            yield Telemetry.model_validate_json(m.data)

    def commands(self) -> Iterator[Command]:
        for m in self.messages((_COMMAND,)):
            yield Command.model_validate_json(m.data)

    def counts(self) -> dict[str, int]:
        """Messages per channel (frame/meta not counted separately from frame)."""
        out: dict[str, int] = {}
        for m in self.messages():
            if m.channel != "frame/meta":
                key = "frame" if m.channel.startswith("frame") else m.channel
                out[key] = out.get(key, 0) + 1
        return out


def _meta_from_image(img: Any, m: RecordedMessage, car_id: str, t: int) -> FrameMeta:
    if m.schema_name == "foxglove.CompressedImage":
        import cv2

        arr = cv2.imdecode(np.frombuffer(img.data, np.uint8), cv2.IMREAD_COLOR)
        h, w = arr.shape[:2] if arr is not None else (1, 1)
        return FrameMeta(car_id=car_id, frame_id=m.sequence, capture_time_ns=t, width=w, height=h, encoding="jpeg")
    pix = img.encoding if img.encoding in ("rgb8", "bgr8", "mono8") else "rgb8"
    return FrameMeta(
        car_id=car_id,
        frame_id=m.sequence,
        capture_time_ns=t,
        width=img.width,
        height=img.height,
        channels=1 if pix == "mono8" else 3,
        pixel_format=pix,
    )


def decode_image(meta: FrameMeta, data: bytes | memoryview) -> np.ndarray:
    """Stored frame bytes → RGB uint8 H×W×3 (JPEG decoded, BGR swapped, mono repeated)."""
    if meta.encoding == "jpeg":
        import cv2

        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise RecordingError(f"frame {meta.frame_id}: JPEG does not decode")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    img = np.frombuffer(data, np.uint8).reshape(meta.height, meta.width, meta.channels)
    if meta.pixel_format == "bgr8":
        return np.ascontiguousarray(img[..., ::-1])
    if meta.pixel_format == "mono8":
        return np.repeat(img, 3, axis=2)
    return img


def open_recording(path: str | os.PathLike[str]) -> Recording:
    """Open a recording for reading (complete, or cut short by a crash)."""
    return Recording(path)


def datagram_wire(receive_time_ns: int, payload: bytes | memoryview) -> bytes:
    """The ``keys.telemetry_raw`` payload: 8-byte little-endian receive time + the datagram."""
    return struct.pack("<Q", receive_time_ns) + bytes(payload)


def parse_datagram_wire(buf: bytes | memoryview) -> tuple[int, bytes]:
    if len(buf) < 8:
        raise ValueError(f"raw telemetry payload is {len(buf)} bytes, shorter than its 8-byte time stamp")
    return struct.unpack_from("<Q", buf)[0], bytes(memoryview(buf)[8:])
