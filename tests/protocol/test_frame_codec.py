import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.frame_codec import HEADER_SIZE, FrameDecodeError, decode_frame, encode_frame
from protocol.messages import FrameMeta


@given(
    w=st.integers(1, 40),
    h=st.integers(1, 30),
    c=st.sampled_from([1, 3]),
    frame_id=st.integers(0, 2**63),
    t=st.integers(0, 2**63),
    session_time=st.one_of(st.none(), st.floats(-1e6, 1e6)),
    car=st.from_regex(r"[A-Za-z0-9_\-]{1,16}", fullmatch=True),
    seed=st.integers(0, 2**32 - 1),
)
@settings(max_examples=60, deadline=None)
def test_raw_frame_round_trip(w, h, c, frame_id, t, session_time, car, seed):
    img = np.random.default_rng(seed).integers(0, 256, (h, w, c), dtype=np.uint8)
    meta = FrameMeta(
        car_id=car,
        frame_id=frame_id,
        capture_time_ns=t,
        session_time=session_time,
        width=w,
        height=h,
        channels=c,
        pixel_format="mono8" if c == 1 else "rgb8",
    )
    decoded = decode_frame(encode_frame(meta, img))
    assert decoded.meta == meta
    np.testing.assert_array_equal(decoded.image(), img)


def test_jpeg_payload_passes_through():
    meta = FrameMeta(frame_id=3, capture_time_ns=9, width=4, height=2, encoding="jpeg")
    d = decode_frame(encode_frame(meta, b"\xff\xd8fakejpeg"))
    assert bytes(d.data) == b"\xff\xd8fakejpeg"
    with pytest.raises(FrameDecodeError, match="jpeg"):
        d.image()


def test_shape_mismatch_is_refused_on_encode():
    meta = FrameMeta(frame_id=0, capture_time_ns=0, width=4, height=2)
    with pytest.raises(ValueError, match="does not match"):
        encode_frame(meta, np.zeros((3, 4, 3), np.uint8))


@pytest.mark.parametrize(
    "mutate,reason",
    [
        (lambda b: b[:10], "shorter than"),
        (lambda b: b"XXXX" + b[4:], "magic"),
        (lambda b: b[:4] + b"\x09" + b[5:], "version"),
        (lambda b: b[:-1], "needs"),
    ],
)
def test_bad_payloads_name_the_problem(mutate, reason):
    meta = FrameMeta(frame_id=0, capture_time_ns=0, width=4, height=2)
    good = encode_frame(meta, np.zeros((2, 4, 3), np.uint8))
    with pytest.raises(FrameDecodeError, match=reason):
        decode_frame(mutate(good))


@given(st.binary(max_size=HEADER_SIZE + 64))
@settings(max_examples=200)
def test_random_bytes_raise_only_frame_decode_error(data):
    try:
        decoded = decode_frame(data)
    except FrameDecodeError as exc:
        assert str(exc)
    else:
        assert decoded.meta.width * decoded.meta.height > 0
