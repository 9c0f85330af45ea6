"""Frame sources, chosen by a spec string: ``sim:INSTANCE``, ``screen[:MONITOR]``, ``window:TITLE``,
``video:PATH``, ``images:DIR``. Each crops and shrinks at the source (see capture_agent.resize)."""

from __future__ import annotations

from capture_agent.resize import FrameProcessor
from capture_agent.sources.base import CapturedFrame, FrameSource
from protocol.errors import UsageError

SPEC_HELP = "sim:INSTANCE | screen[:MONITOR] | window:TITLE | video:PATH | images:DIR"


def open_source(
    spec: str, processor: FrameProcessor, rate_hz: float | None = None, loop: bool = False, screen_backend: str = "auto"
) -> FrameSource:
    """Build the source a spec names; UsageError for a malformed spec."""
    kind, _, arg = spec.partition(":")
    if kind == "sim":
        if not arg:
            raise UsageError("sim source needs an instance name: sim:INSTANCE")
        from capture_agent.sources.sim import SimScreenSource

        return SimScreenSource(arg, processor, rate_hz)
    if kind == "screen":
        from capture_agent.sources.screen import ScreenSource

        try:
            monitor = int(arg) if arg else 1
        except ValueError:
            raise UsageError(f"screen source {spec!r}: monitor must be a number") from None
        return ScreenSource(processor, monitor=monitor, rate_hz=rate_hz, backend=screen_backend)
    if kind == "window":
        from capture_agent.sources.screen import ScreenSource

        if not arg:
            raise UsageError("window source needs a title: window:TITLE")
        return ScreenSource(processor, window=arg, rate_hz=rate_hz, backend="mss")
    if kind in ("video", "images"):
        if not arg:
            raise UsageError(f"{kind} source needs a path: {kind}:PATH")
        from capture_agent.sources.files import ImageFolderSource, VideoSource

        cls = VideoSource if kind == "video" else ImageFolderSource
        return cls(arg, processor, rate_hz, loop=loop)
    raise UsageError(f"frame source {spec!r} is not one of {SPEC_HELP}")


__all__ = ["SPEC_HELP", "CapturedFrame", "FrameSource", "open_source"]
