"""Zenoh session settings shared by every role (built here as JSON so protocol needs no zenoh import).

Defaults suit one machine: peer mode, explicit endpoints, multicast scouting off. A role does
``zenoh.open(zenoh.Config.from_json5(settings.to_json5()))``.
"""

from __future__ import annotations

import json
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


class ZenohSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")

    mode: Literal["peer", "client", "router"] = "peer"
    connect: list[str] = Field(default_factory=list, description="endpoints to connect to, e.g. tcp/10.0.0.2:7447")
    listen: list[str] = Field(default_factory=list, description="endpoints to listen on, e.g. tcp/0.0.0.0:7447")
    multicast_scouting: bool = False
    connect_timeout_ms: int = Field(default=2000, ge=-1, description="-1: wait forever for the first connection")
    shared_memory: bool = True

    @field_validator("connect", "listen")
    @classmethod
    def _endpoints(cls, eps: list[str]) -> list[str]:
        for ep in eps:
            proto, _, addr = ep.partition("/")
            if proto not in ("tcp", "udp", "quic", "tls", "unixsock-stream", "ws") or not addr:
                raise ValueError(f"endpoint {ep!r} is not PROTOCOL/ADDRESS (e.g. tcp/127.0.0.1:7447)")
        return eps

    def to_json5(self) -> str:
        cfg: dict = {
            "mode": self.mode,
            "scouting": {"multicast": {"enabled": self.multicast_scouting}},
            "transport": {"shared_memory": {"enabled": self.shared_memory}},
        }
        if self.connect:
            cfg["connect"] = {"endpoints": self.connect, "timeout_ms": self.connect_timeout_ms}
            # keep retrying a lost peer quickly so a restarted server is found again
            cfg["connect"]["retry"] = {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}
        if self.listen:
            cfg["listen"] = {"endpoints": self.listen}
        return json.dumps(cfg)


def add_zenoh_arguments(parser, default_mode: str = "peer") -> None:  # argparse.ArgumentParser
    """The same --mode/--connect/--listen flags on every role's command."""
    g = parser.add_argument_group("zenoh")
    g.add_argument("--mode", choices=["peer", "client", "router"], default=default_mode)
    g.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="e.g. tcp/127.0.0.1:7447")
    g.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", help="e.g. tcp/127.0.0.1:7447")
    g.add_argument("--multicast-scouting", action="store_true", help="find peers by multicast (off by default)")


def settings_if_given(args) -> ZenohSettings | None:
    """The flags' settings when the user gave any Zenoh flag, else None (so a config file decides)."""
    given = args.mode != "peer" or args.connect or args.listen or args.multicast_scouting
    return settings_from_args(args) if given else None


def settings_from_args(args) -> ZenohSettings:
    return ZenohSettings(
        mode=args.mode, connect=args.connect, listen=args.listen, multicast_scouting=args.multicast_scouting
    )
