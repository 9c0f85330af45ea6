"""Agent configuration: defaults < config file (TOML or JSON) < environment (DEEPRACING_AGENT_*) < flags.

Nested fields use ``__`` in the environment, e.g. ``DEEPRACING_AGENT_DEADMAN__TIMEOUT_MS=150`` or
``DEEPRACING_AGENT_ZENOH__CONNECT='["tcp/10.0.0.2:7447"]'``. The defaults run the demo: the
simulator's screen ``sim:default``, telemetry on UDP 20777, no joystick, no recording.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import Field, ValidationInfo, field_validator
from pydantic_settings import SettingsConfigDict

from capture_agent.joystick.base import Calibration
from capture_agent.joystick.deadman import DeadmanSettings
from capture_agent.resize import Roi
from protocol.argtypes import parse_size
from protocol.settings import LayeredSettings
from protocol.zenoh_config import ZenohSettings


class AgentSettings(LayeredSettings):
    model_config = SettingsConfigDict(env_prefix="DEEPRACING_AGENT_", env_nested_delimiter="__", extra="forbid")

    car: str = Field(default="0", description="car id: the <car> of every key and topic")
    frame_source: str | None = Field(
        default="sim:default",
        description="sim:INSTANCE | screen[:MONITOR] | window:TITLE | video:PATH | images:DIR | none",
    )
    frame_size: str = Field(default="200x66", description="model input WxH")
    allow_aspect_mismatch: bool = Field(
        default=False, description="accept a roi whose aspect is off the model input's by more than 3 %"
    )
    roi: str | None = Field(default=None, description="crop X,Y,W,H in source pixels before resizing")
    encoding: Literal["raw", "jpeg"] = "raw"
    jpeg_quality: int = Field(default=90, ge=10, le=100)
    rate_hz: float | None = Field(default=None, gt=0, description="max frame rate (None: every source frame)")
    resize: Literal["fast", "area", "linear"] = "fast"
    loop: bool = Field(default=False, description="loop video/image sources")
    screen_backend: Literal["auto", "mss", "dxcam"] = "auto"
    display_delay_ms: float = Field(
        default=0.0,
        ge=0.0,
        le=500.0,
        description="the game's frame → screen delay: a grabbed frame shows the game at the clock-sync time minus this"
        " (measure it: docs/game-host.md; not applied to sim: frames, which carry their exact time)",
    )
    ring_capacity: int = Field(default=16, ge=1, le=4096, description="frames kept in the image ring buffer")

    udp_host: str = "0.0.0.0"
    udp_port: int | None = Field(default=20777, ge=0, le=65535, description="None: no UDP listener")
    udp_rcvbuf: int = Field(default=8 * 1024 * 1024, ge=65536)
    replay_capture: Path | None = Field(
        default=None, description="feed a pcap/pcapng capture instead of/as well as UDP"
    )
    replay_speed: float = Field(default=1.0, ge=0.0, description="1 = real time, 0 = as fast as possible")
    publish_raw: bool = Field(default=True, description="publish raw datagrams on keys.telemetry_raw")
    all_cars: bool = Field(
        default=False, description="also publish every car's pose as keys.telemetry('<car>-<index>')"
    )

    record: Path | None = Field(default=None, description="record the session to this MCAP file")
    record_queue: int = Field(default=16384, ge=16)
    record_chunk_kb: int = Field(default=256, ge=4)
    record_compression: Literal["zstd", "lz4", "none"] = "zstd"

    joystick: str = Field(default="none", description="none | sim:INSTANCE | vjoy[:ID] | vigem | uinput")
    calibration: Calibration = Field(default_factory=Calibration)
    deadman: DeadmanSettings = Field(default_factory=DeadmanSettings)

    zenoh: ZenohSettings = Field(default_factory=ZenohSettings)
    status_interval_s: float = Field(default=5.0, ge=0.0, description="0: no status line")
    process_priority: Literal["normal", "high"] = Field(
        default="normal", description="high: nice −10 / HIGH_PRIORITY_CLASS"
    )
    helper_threads: Literal["batch", "normal"] = Field(
        default="batch",
        description="batch: the agent's helper threads are SCHED_BATCH and never preempt the capture loop (Linux)",
    )
    resize_threads: int = Field(
        default=1,
        ge=0,
        le=64,
        description="OpenCV threads for the resize (0: OpenCV's default, one per core)",
    )
    gil_switch_interval_s: float = Field(
        default=0.0005, gt=0.0, le=0.1, description="sys.setswitchinterval for the agent"
    )

    @field_validator("frame_size")
    @classmethod
    def _size(cls, v: str) -> str:
        parse_size(v)
        return v

    @field_validator("car")
    @classmethod
    def _car(cls, v: str) -> str:  # checked here, not first when the publisher opens, so it is one line
        from protocol import keys

        return keys.check_car_id(v)

    @field_validator("roi")
    @classmethod
    def _roi(cls, v: str | None, info: ValidationInfo) -> str | None:
        if v is not None:
            roi = Roi.parse(v)
            if "frame_size" in info.data:  # a bad frame_size is reported on its own
                from capture_agent.calibrate import check_aspect

                check_aspect(roi, parse_size(info.data["frame_size"]), bool(info.data.get("allow_aspect_mismatch")))
        return v

    @property
    def size(self) -> tuple[int, int]:
        return parse_size(self.frame_size)

    @property
    def roi_box(self) -> Roi | None:
        return Roi.parse(self.roi) if self.roi else None


def load_settings(config_file: str | Path | None = None, overrides: dict[str, Any] | None = None) -> AgentSettings:
    """Merge the layers; a bad value anywhere is a UsageError naming the field."""
    return AgentSettings.load(config_file, "agent", overrides)
