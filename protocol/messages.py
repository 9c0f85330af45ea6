"""Pydantic schemas of the messages that travel between roles (JSON on the wire, except frames).

Every message derived from a frame carries that frame's id and capture time (the agent's
``time.monotonic_ns`` clock), so end-to-end latency can be measured per frame.
"""

from __future__ import annotations

from typing import Literal, get_args

from pydantic import BaseModel, ConfigDict, Field, field_validator

# The controller's steering laws (docs/controller.md, step 4): a checkpoint may name the one it was
# trained through, and the server sends that name with every prediction.
Steering = Literal["pursuit", "curvature"]
STEERING_LAWS: tuple[str, ...] = get_args(Steering)  # the names, for command-line choices

SCHEMA_VERSION = 1


class _Message(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=False)

    schema_version: int = SCHEMA_VERSION

    def to_bytes(self) -> bytes:
        return self.model_dump_json().encode()

    @classmethod
    def from_bytes(cls, payload: bytes | bytearray | memoryview):
        return cls.model_validate_json(bytes(payload))


class Vec3(BaseModel):
    model_config = ConfigDict(extra="forbid")
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0


class Quaternion(BaseModel):
    """Orientation as a unit quaternion (w, x, y, z)."""

    model_config = ConfigDict(extra="forbid")
    w: float = 1.0
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0


class FrameMeta(_Message):
    """Header of one captured driver's-view frame; the pixels travel beside it as bytes."""

    car_id: str = "0"
    frame_id: int = Field(ge=0)
    capture_time_ns: int = Field(ge=0, description="agent monotonic clock at capture")
    session_time: float | None = Field(
        default=None, description="estimated game session time (s) from the online clock sync"
    )
    width: int = Field(gt=0)
    height: int = Field(gt=0)
    channels: Literal[1, 3] = 3
    encoding: Literal["raw", "jpeg"] = "raw"
    pixel_format: Literal["rgb8", "bgr8", "mono8"] = "rgb8"


class Telemetry(_Message):
    """Ego state of one car, in the game's world frame (x, z on the ground, y up), SI units."""

    car_id: str = "0"
    receive_time_ns: int = Field(ge=0, description="agent monotonic clock when the datagram arrived")
    session_time: float = Field(description="game session time (s) carried by the packet")
    game_frame: int = Field(default=0, ge=0, description="the game's frame identifier")
    packet_format: int = 2019
    session_uid: int = 0
    position: Vec3 = Field(default_factory=Vec3)
    velocity: Vec3 = Field(default_factory=Vec3)
    forward: Vec3 = Field(default_factory=lambda: Vec3(x=0.0, y=0.0, z=1.0), description="unit vector")
    right: Vec3 = Field(
        default_factory=lambda: Vec3(x=-1.0, y=0.0, z=0.0),
        description="unit vector; the game world is right-handed with y up, so facing +z the right side is -x",
    )
    orientation: Quaternion = Field(default_factory=Quaternion)
    speed: float = Field(default=0.0, description="m/s")
    steer: float = Field(
        default=0.0, ge=-1.0, le=1.0, description="+1 = full left lock (the game's m_steer, sign flipped)"
    )
    throttle: float = Field(default=0.0, ge=0.0, le=1.0)
    brake: float = Field(default=0.0, ge=0.0, le=1.0)
    gear: int = 0
    lap: int = 0
    lap_distance: float = 0.0
    lap_time: float = 0.0


class Timing(BaseModel):
    """Per-stage latency breakdown in milliseconds; a stage that did not happen stays None."""

    model_config = ConfigDict(extra="forbid")
    transport_ms: float | None = None
    queue_ms: float | None = None
    preprocess_ms: float | None = None
    model_ms: float | None = None
    controller_ms: float | None = None
    total_ms: float | None = Field(default=None, description="frame capture → this message sent")


class Prediction(_Message):
    """Bézier control points in the ego frame (x forward, y left, metres) at the frame's time."""

    car_id: str = "0"
    frame_id: int = Field(ge=0)
    capture_time_ns: int = Field(ge=0)
    session_time: float | None = None
    control_points: list[tuple[float, float]] = Field(min_length=2)
    order: int = Field(ge=1)
    horizon_s: float = Field(gt=0)
    model_id: str
    model_version: str = "0"
    speed_scale: float | None = Field(
        default=None,
        gt=0,
        description="the checkpoint's speed calibration: the controller multiplies the curve's speed by it "
        "unless it is given a speed scale of its own (absent: 1.0)",
    )
    steering: Steering | None = Field(
        default=None,
        description="the steering law the checkpoint was trained through: the controller uses it unless it is "
        "given one of its own (absent: pursuit)",
    )
    publish_time_ns: int = Field(default=0, ge=0, description="server monotonic clock when sent")
    timing: Timing = Field(default_factory=Timing)

    @field_validator("control_points")
    @classmethod
    def _finite(cls, pts: list[tuple[float, float]]) -> list[tuple[float, float]]:
        for p in pts:
            for v in p:
                if v != v or v in (float("inf"), float("-inf")):
                    raise ValueError("control points must be finite")
        return pts

    def to_bytes(self) -> bytes:
        """Without ``speed_scale`` or ``steering`` when there is none: the bytes an older controller (which
        forbids unknown fields) still reads, so only a checkpoint that carries one needs a controller that
        knows the field."""
        unset = {k for k in ("speed_scale", "steering") if getattr(self, k) is None}
        return self.model_dump_json(exclude=unset or None).encode()

    def model_post_init(self, __context: object) -> None:
        if len(self.control_points) != self.order + 1:
            raise ValueError(
                f"a degree-{self.order} curve has {self.order + 1} control points, got {len(self.control_points)}"
            )


class Command(_Message):
    """A joystick command for one car."""

    car_id: str = "0"
    sequence: int = Field(ge=0)
    steer: float = Field(ge=-1.0, le=1.0, description="+1 = full left (REP-103: positive yaw is left)")
    throttle: float = Field(ge=0.0, le=1.0)
    brake: float = Field(ge=0.0, le=1.0)
    source_frame_id: int | None = Field(default=None, description="frame of the prediction it came from")
    capture_time_ns: int | None = Field(default=None, description="capture time of that frame")
    safe: bool = Field(default=False, description="a fail-safe command (stale or no prediction)")
    reason: str = ""
    publish_time_ns: int = Field(default=0, ge=0)
    timing: Timing = Field(default_factory=Timing)
