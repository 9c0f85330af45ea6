"""The agent's hot-path frame packer gives the bytes encode_frame gives, and decode_frame reads them."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from protocol.frame_codec import FramePacker, decode_frame, encode_frame
from protocol.messages import FrameMeta


@given(
    car=st.text(st.characters(codec="utf-8", exclude_categories=("Cs",)), min_size=1, max_size=20),
    frame_id=st.integers(0, 2**63 - 1),
    t=st.integers(0, 2**63 - 1),
    session=st.none() | st.floats(allow_nan=False, allow_infinity=False),
    w=st.integers(1, 40),
    h=st.integers(1, 30),
)
def test_packer_matches_encode_frame(car, frame_id, t, session, w, h) -> None:
    img = np.arange(w * h * 3, dtype=np.uint32).astype(np.uint8).reshape(h, w, 3)
    meta = FrameMeta(car_id=car, frame_id=frame_id, capture_time_ns=t, session_time=session, width=w, height=h)
    packed = FramePacker(car, w, h).pack(frame_id, t, session, img)
    assert packed == encode_frame(meta, img)
    back = decode_frame(packed)
    assert back.meta.frame_id == frame_id and back.meta.capture_time_ns == t and back.meta.car_id == car
    assert (back.meta.session_time is None) == (session is None or math.isnan(session))
    assert np.array_equal(back.image(), img)


def test_packer_jpeg_and_bad_input() -> None:
    jpg = b"\xff\xd8fake"
    meta = FrameMeta(frame_id=3, capture_time_ns=4, width=200, height=66, encoding="jpeg")
    assert FramePacker("0", 200, 66, encoding="jpeg").pack(3, 4, None, jpg) == encode_frame(meta, jpg)
    p = FramePacker("0", 200, 66)
    with pytest.raises(ValueError, match="bytes"):
        p.pack(0, 0, None, np.zeros((66, 199, 3), np.uint8))
    with pytest.raises(ValueError, match="≥ 0"):
        p.pack(-1, 0, None, np.zeros((66, 200, 3), np.uint8))
    with pytest.raises(ValueError):
        FramePacker("0", 0, 66)  # FrameMeta's own validation
