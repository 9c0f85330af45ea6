"""The F1 games' UDP telemetry (packet formats 2019–2026): decode, encode, captures, ego state.

    from protocol import f1
    pkt = f1.decode(datagram)            # f1.Packet or f1.Rejection, never raises
    rec = f1.new_packet(2019, f1.PacketId.MOTION); rec["header"]["session_time"] = 1.0
    f1.encode(rec) -> bytes

See docs/f1-telemetry.md.
"""

from protocol.f1 import ego
from protocol.f1.ego import EgoState, EgoTracker
from protocol.f1.packet import (
    Layout,
    Packet,
    Rejection,
    RejectionKind,
    decode,
    encode,
    layout,
    layouts,
    new_packet,
)
from protocol.f1.spec import FORMATS, PacketId

__all__ = [
    "FORMATS",
    "EgoState",
    "EgoTracker",
    "Layout",
    "Packet",
    "PacketId",
    "Rejection",
    "RejectionKind",
    "decode",
    "ego",
    "encode",
    "layout",
    "layouts",
    "new_packet",
]
