"""Compact binary codec for frames: a fixed 40-byte header + car id + image bytes, no JSON.

Layout (little endian)::

    magic "DRF1" | version u8 | encoding u8 | pixel_format u8 | channels u8 |
    width u16 | height u16 | frame_id u64 | capture_time_ns u64 | session_time f64 (NaN = none) |
    car_id_len u8 | reserved 3 bytes | car_id | image bytes

``raw`` images are height × width × channels uint8, row-major; ``jpeg`` images are a JPEG file.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Literal

import numpy as np

from protocol.messages import FrameMeta

MAGIC = b"DRF1"
VERSION = 1
_HEADER = struct.Struct("<4sBBBBHHQQdB3x")
HEADER_SIZE = _HEADER.size
_ENCODINGS = ("raw", "jpeg")
_PIXEL_FORMATS = ("rgb8", "bgr8", "mono8")
MAX_DIMENSION = 8192


class FrameDecodeError(ValueError):
    """A frame payload that cannot be decoded; the message says why."""


@dataclass(frozen=True, slots=True)
class DecodedFrame:
    meta: FrameMeta
    data: memoryview

    def image(self) -> np.ndarray:
        """The raw image as a (H, W, C) uint8 view over the payload (no copy)."""
        if self.meta.encoding != "raw":
            raise FrameDecodeError(f"frame {self.meta.frame_id} is {self.meta.encoding}, not raw")
        m = self.meta
        return np.frombuffer(self.data, dtype=np.uint8).reshape(m.height, m.width, m.channels)


def encode_frame(meta: FrameMeta, image: bytes | bytearray | memoryview | np.ndarray) -> bytes:
    """Header + pixels in one buffer. A numpy image must match the meta's shape."""
    if isinstance(image, np.ndarray):
        expected = (meta.height, meta.width, meta.channels)
        if meta.encoding == "raw" and (*image.shape[:2], image.shape[2] if image.ndim == 3 else 1) != expected:
            raise ValueError(f"image shape {image.shape} does not match meta {expected}")
        image = np.ascontiguousarray(image, dtype=np.uint8).data
    car = _car_bytes(meta.car_id)
    return _pack(_fixed_fields(meta), meta.frame_id, meta.capture_time_ns, meta.session_time, car, image)


def _car_bytes(car_id: str) -> bytes:
    car = car_id.encode()
    if len(car) > 255:
        raise ValueError("car id longer than 255 bytes")
    return car


def _fixed_fields(meta: FrameMeta) -> tuple:
    """The header fields that stay the same for every frame of one stream."""
    return (
        MAGIC,
        VERSION,
        _ENCODINGS.index(meta.encoding),
        _PIXEL_FORMATS.index(meta.pixel_format),
        meta.channels,
        meta.width,
        meta.height,
    )


def _pack(fixed: tuple, frame_id: int, capture_time_ns: int, session_time: float | None, car: bytes, image) -> bytes:
    st = math.nan if session_time is None else session_time
    return b"".join((_HEADER.pack(*fixed, frame_id, capture_time_ns, st, len(car)), car, image))


class FramePacker:
    """``encode_frame`` for a stream of frames of one car, size and encoding, without a FrameMeta
    per frame: the fixed header fields are validated once, here.

    The capture agent packs every frame on its capture → publish path right after a 2.7 MB resize
    has left the caches cold; there, building and validating a FrameMeta and encoding it took
    p50 40 µs / p99 120–140 µs, packing the same bytes this way p50 11 µs / p99 21–27 µs.
    """

    def __init__(
        self,
        car_id: str,
        width: int,
        height: int,
        channels: Literal[1, 3] = 3,
        encoding: Literal["raw", "jpeg"] = "raw",
        pixel_format: Literal["rgb8", "bgr8", "mono8"] = "rgb8",
    ):
        meta = FrameMeta(  # validates every fixed field
            car_id=car_id,
            frame_id=0,
            capture_time_ns=0,
            width=width,
            height=height,
            channels=channels,
            encoding=encoding,
            pixel_format=pixel_format,
        )
        self.meta = meta
        self._car = _car_bytes(meta.car_id)
        self._fixed = _fixed_fields(meta)
        self._raw_bytes = width * height * channels if encoding == "raw" else None

    def pack(
        self,
        frame_id: int,
        capture_time_ns: int,
        session_time: float | None,
        image: bytes | bytearray | memoryview | np.ndarray,
    ) -> bytes:
        """The same bytes as ``encode_frame(meta with these fields, image)``."""
        if isinstance(image, np.ndarray):
            image = np.ascontiguousarray(image, dtype=np.uint8).data
        data = memoryview(image)
        if self._raw_bytes is not None and data.nbytes != self._raw_bytes:
            raise ValueError(f"raw image of {data.nbytes} bytes, the packer's size needs {self._raw_bytes}")
        if frame_id < 0 or capture_time_ns < 0:
            raise ValueError("frame id and capture time must be ≥ 0")
        return _pack(self._fixed, frame_id, capture_time_ns, session_time, self._car, data)


def decode_frame(payload: bytes | bytearray | memoryview) -> DecodedFrame:
    """Parse and validate a frame; raises FrameDecodeError naming the problem."""
    buf = memoryview(payload)
    if buf.nbytes < HEADER_SIZE:
        raise FrameDecodeError(f"frame payload is {buf.nbytes} bytes, shorter than the {HEADER_SIZE}-byte header")
    magic, version, enc, pix, channels, width, height, frame_id, t_ns, st, car_len = _HEADER.unpack_from(buf)
    if magic != MAGIC:
        raise FrameDecodeError(f"bad magic {bytes(magic)!r}, expected {MAGIC!r}")
    if version != VERSION:
        raise FrameDecodeError(f"frame codec version {version} is not supported (expected {VERSION})")
    if enc >= len(_ENCODINGS) or pix >= len(_PIXEL_FORMATS):
        raise FrameDecodeError(f"unknown encoding {enc} or pixel format {pix}")
    if channels not in (1, 3):
        raise FrameDecodeError(f"{channels} channels; 1 or 3 expected")
    if not (0 < width <= MAX_DIMENSION and 0 < height <= MAX_DIMENSION):
        raise FrameDecodeError(f"image size {width}x{height} out of range")
    start = HEADER_SIZE + car_len
    if buf.nbytes < start:
        raise FrameDecodeError("frame payload truncated inside the car id")
    try:
        car = bytes(buf[HEADER_SIZE:start]).decode()
    except UnicodeDecodeError as exc:
        raise FrameDecodeError("car id is not UTF-8") from exc
    data = buf[start:]
    encoding = _ENCODINGS[enc]
    if encoding == "raw" and data.nbytes != width * height * channels:
        raise FrameDecodeError(
            f"raw {width}x{height}x{channels} image needs {width * height * channels} bytes, got {data.nbytes}"
        )
    if encoding == "jpeg" and data.nbytes == 0:
        raise FrameDecodeError("empty JPEG payload")
    try:
        meta = FrameMeta(
            car_id=car or "0",
            frame_id=frame_id,
            capture_time_ns=t_ns,
            session_time=None if math.isnan(st) else st,
            width=width,
            height=height,
            channels=channels,
            encoding=encoding,
            pixel_format=_PIXEL_FORMATS[pix],
        )
    except ValueError as exc:
        raise FrameDecodeError(f"invalid frame header: {exc}") from exc
    return DecodedFrame(meta=meta, data=data)
