"""Request–reply input: a window of C frames in one binary payload, and image decoding for the server.

Window payload (Zenoh query payload and the HTTP body ``application/x-deepracing-window``)::

    repeat C times:  length u32 little-endian | one protocol.frame_codec frame (raw or jpeg)

oldest frame first. numpy + cv2 only (no torch), so clients can import it.
"""

from __future__ import annotations

import struct

import numpy as np

from protocol.frame_codec import DecodedFrame, FrameDecodeError, decode_frame, encode_frame
from protocol.messages import FrameMeta

_LEN = struct.Struct("<I")
MEDIA_TYPE = "application/x-deepracing-window"


class InputError(ValueError):
    """Input the server cannot use; the message names the problem (becomes a 4xx / a query error)."""

    def __init__(self, message: str, code: str = "bad_input"):
        super().__init__(message)
        self.code = code


def encode_window(frames: list[tuple[FrameMeta, np.ndarray | bytes]]) -> bytes:
    parts = []
    for meta, image in frames:
        buf = encode_frame(meta, image)
        parts += [_LEN.pack(len(buf)), buf]
    return b"".join(parts)


def decode_window(payload: bytes | memoryview, max_frames: int = 64) -> list[DecodedFrame]:
    buf = memoryview(payload)
    out: list[DecodedFrame] = []
    pos = 0
    while pos < buf.nbytes:
        if len(out) >= max_frames:
            raise InputError(f"window holds more than {max_frames} frames", "too_many_frames")
        if buf.nbytes - pos < _LEN.size:
            raise InputError(
                f"window truncated: {buf.nbytes - pos} stray bytes where a u32 length was expected", "malformed_window"
            )
        (n,) = _LEN.unpack_from(buf, pos)
        pos += _LEN.size
        if n > buf.nbytes - pos:
            raise InputError(
                f"frame {len(out)} claims {n} bytes but only {buf.nbytes - pos} remain", "malformed_window"
            )
        try:
            out.append(decode_frame(buf[pos : pos + n]))
        except FrameDecodeError as exc:
            raise InputError(f"frame {len(out)}: {exc}", "malformed_frame") from exc
        pos += n
    if not out:
        raise InputError("empty window: no frames", "malformed_window")
    return out


def to_rgb(frame: DecodedFrame, shape: tuple[int, int, int], resize: bool = False) -> np.ndarray:
    """The frame as (H, W, 3) uint8 RGB of the model's size; InputError if it cannot be."""
    m = frame.meta
    if m.encoding == "jpeg":
        img = decode_image_bytes(bytes(frame.data))
    else:
        img = frame.image()
        if m.pixel_format == "mono8" or m.channels == 1:
            img = np.repeat(img.reshape(m.height, m.width, 1), 3, axis=2)
        elif m.pixel_format == "bgr8":
            img = img[..., ::-1]
    return fit_shape(img, shape, resize, f"frame {m.frame_id}")


def fit_shape(img: np.ndarray, shape: tuple[int, int, int], resize: bool, what: str) -> np.ndarray:
    h, w, _ = shape
    if img.shape[:2] != (h, w):
        if not resize:
            raise InputError(
                f"{what} is {img.shape[1]}x{img.shape[0]}; the model takes {w}x{h} (or start the server with --resize)",
                "wrong_shape",
            )
        import cv2

        img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
    return img


def decode_image_bytes(data: bytes) -> np.ndarray:
    """PNG/JPEG file bytes → (H, W, 3) uint8 RGB."""
    import cv2

    if not data:
        raise InputError("empty image", "bad_image")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError("image is not a decodable PNG or JPEG", "bad_image")
    return np.ascontiguousarray(img[..., ::-1])


def array_window(arr: np.ndarray, context: int, shape: tuple[int, int, int]) -> np.ndarray:
    """A .npy window (C, H, W, 3), uint8 or float in [0, 255] → uint8; rejects NaN/inf and wrong shapes."""
    if arr.dtype.kind not in "uif":
        raise InputError(f"array dtype {arr.dtype} is not numeric", "bad_dtype")
    if arr.shape != (context, *shape):
        raise InputError(f"array shape {arr.shape}; expected {(context, *shape)} (C, H, W, 3)", "wrong_shape")
    if arr.dtype.kind == "f":
        if not np.isfinite(arr).all():
            raise InputError(f"array contains {int((~np.isfinite(arr)).sum())} NaN/inf values", "non_finite")
        if arr.min() < 0 or arr.max() > 255:
            raise InputError("float pixel values must lie in [0, 255]", "out_of_range")
        arr = np.rint(arr)
    elif arr.min() < 0 or arr.max() > 255:
        raise InputError("integer pixel values must lie in [0, 255]", "out_of_range")
    return arr.astype(np.uint8)
