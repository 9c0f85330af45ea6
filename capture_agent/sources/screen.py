"""Desktop or window capture: mss everywhere, dxcam on Windows when installed (faster, DXGI).

Both are imported only here, when a screen source is opened. ``window:TITLE`` grabs a window's
client area (no title bar or borders), asked anew on every grab so a moved or resized window is
followed (window.py); it uses mss, which takes desktop coordinates. dxcam grabs whole outputs in
their own coordinates, and telling which output a desktop rectangle lies on would need dxcam's
private fields: for the fastest path give ``screen:N`` with the ``--roi`` from `deepracing calibrate`
and a borderless window that stays put.
"""

from __future__ import annotations

import sys

import numpy as np

from capture_agent.resize import FrameProcessor
from capture_agent.sources.base import CapturedFrame, FrameSource
from capture_agent.sources.window import Rect, WindowSystem, WindowTracker, grab_region
from protocol.clock_now import now_ns
from protocol.errors import UsageError


class ScreenSource(FrameSource):
    name = "screen"

    def __init__(
        self,
        processor: FrameProcessor,
        monitor: int = 1,
        window: str | None = None,
        rate_hz: float | None = 60.0,
        backend: str = "auto",
        windows: WindowSystem | None = None,
    ):
        super().__init__(processor, rate_hz or 60.0)
        self.monitor, self.window = monitor, window
        self._dxcam = None
        self._mss = None
        self._tracker: WindowTracker | None = None
        if backend not in ("auto", "mss", "dxcam"):
            raise UsageError(f"screen backend {backend!r} is not auto, mss or dxcam")
        if backend in ("auto", "dxcam") and sys.platform == "win32" and window is None:
            try:
                import dxcam

                self._dxcam = dxcam.create(output_idx=max(0, monitor - 1), output_color="RGB")
                self.name = "screen/dxcam"
            except ImportError:
                if backend == "dxcam":
                    raise UsageError("dxcam is not installed: pip install dxcam (Windows only)") from None
        elif backend == "dxcam":
            raise UsageError("dxcam works on Windows only; use --screen-backend mss")
        if self._dxcam is None:
            try:
                import mss
            except ImportError:
                raise UsageError("mss is not installed: pip install mss") from None
            try:
                self._mss = mss.MSS() if hasattr(mss, "MSS") else mss.mss()
            except Exception as exc:  # no display ($DISPLAY unset), no permission
                raise UsageError(f"screen capture is not available here: {exc}") from None
            self._tracker = WindowTracker(window, windows) if window is not None else None
            mon0 = self._mss.monitors[0]  # the whole virtual desktop
            self._desktop = Rect(mon0["left"], mon0["top"], mon0["width"], mon0["height"])
            if window is None:
                monitors = self._mss.monitors
                if not 0 <= monitor < len(monitors):
                    raise UsageError(f"monitor {monitor} does not exist (this desktop has 1..{len(monitors) - 1})")
                self._region = monitors[monitor]
            self.name = "screen/mss"
        self._index = 0

    def read(self, timeout_s: float = 1.0, out: np.ndarray | None = None) -> CapturedFrame | None:
        deadline = now_ns() + int(timeout_s * 1e9)
        while True:
            now = now_ns()
            if self._due(now):
                break
            if now >= deadline:
                return None
            self._sleep_until(min(deadline, self._next_due))
        t = now_ns()
        if self._dxcam is not None:
            img = self._dxcam.grab()
            if img is None:  # no new frame since the last grab
                return None
            small = self.processor(img, out)
        else:
            region = self._region if self._tracker is None else grab_region(self._tracker, self._desktop)
            if region is None:  # minimised, closed or off the desktop: no frame until it is back
                return None
            shot = self._mss.grab(region)
            small = self.processor(np.asarray(shot), out, bgr=True)  # BGRA
        self._index += 1
        return CapturedFrame(small, t, self._index)

    @property
    def window_moves(self) -> int:
        """How many moves or resizes of the window the grabs have followed."""
        return self._tracker.moves if self._tracker is not None else 0

    def close(self) -> None:
        if self._mss is not None:
            self._mss.close()
            self._mss = None
        if self._dxcam is not None:
            self._dxcam.release()
            self._dxcam = None
