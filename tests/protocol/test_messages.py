import pytest
from pydantic import ValidationError

from protocol.messages import Command, FrameMeta, Prediction, Telemetry, Timing


def test_prediction_round_trips_through_bytes():
    p = Prediction(
        car_id="7",
        frame_id=42,
        capture_time_ns=123,
        control_points=[(0.0, 0.0), (10.0, 0.5), (20.0, 1.0), (30.0, 2.0)],
        order=3,
        horizon_s=1.4,
        model_id="bezier",
        timing=Timing(model_ms=12.5),
    )
    q = Prediction.from_bytes(p.to_bytes())
    assert q == p
    assert q.control_points[2] == (20.0, 1.0)


def test_prediction_carries_the_checkpoints_speed_scale_and_older_messages_have_none():
    base = {"frame_id": 0, "capture_time_ns": 0, "control_points": [(0, 0), (1, 0)], "order": 1, "horizon_s": 1}
    p = Prediction(**base, model_id="m", speed_scale=1.06)
    assert Prediction.from_bytes(p.to_bytes()).speed_scale == 1.06
    plain = Prediction(**base, model_id="m").to_bytes()  # no calibration: the bytes of a server before it
    assert b"speed_scale" not in plain and Prediction.from_bytes(plain).speed_scale is None
    with pytest.raises(ValidationError, match="speed_scale"):
        Prediction(**base, model_id="m", speed_scale=0.0)


def test_prediction_carries_the_checkpoints_steering_law_and_older_messages_have_none():
    base = {"frame_id": 0, "capture_time_ns": 0, "control_points": [(0, 0), (1, 0)], "order": 1, "horizon_s": 1}
    p = Prediction(**base, model_id="m", steering="curvature")
    assert Prediction.from_bytes(p.to_bytes()).steering == "curvature"
    plain = Prediction(**base, model_id="m").to_bytes()  # the bytes of a server before the field
    assert b"steering" not in plain and Prediction.from_bytes(plain).steering is None
    with pytest.raises(ValidationError, match="steering"):
        Prediction(**base, model_id="m", steering="stanley")


def test_prediction_rejects_wrong_point_count_and_nan():
    with pytest.raises(ValidationError, match="control points"):
        Prediction(frame_id=0, capture_time_ns=0, control_points=[(0, 0), (1, 1)], order=3, horizon_s=1, model_id="m")
    with pytest.raises(ValidationError, match="finite"):
        Prediction(
            frame_id=0,
            capture_time_ns=0,
            control_points=[(0, 0), (float("nan"), 1)],
            order=1,
            horizon_s=1,
            model_id="m",
        )


@pytest.mark.parametrize(
    "field,value", [("steer", 1.5), ("steer", -1.01), ("throttle", -0.1), ("brake", 2.0), ("sequence", -1)]
)
def test_command_ranges(field, value):
    fields = {"sequence": 0, "steer": 0.0, "throttle": 0.5, "brake": 0.0, field: value}
    with pytest.raises(ValidationError, match=field):
        Command(**fields)


def test_unknown_fields_are_rejected():
    with pytest.raises(ValidationError, match="extra"):
        Telemetry.model_validate({"session_time": 1.0, "speeed": 3.0})


def test_frame_meta_defaults():
    m = FrameMeta(frame_id=1, capture_time_ns=5, width=200, height=66)
    assert (m.channels, m.encoding, m.pixel_format, m.session_time) == (3, "raw", "rgb8", None)
