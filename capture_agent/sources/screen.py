"""Desktop or window capture: mss everywhere, dxcam on Windows when installed (faster, DXGI).

Both are imported only here, when a screen source is opened. ``window:TITLE`` finds a window's
rectangle on Windows (user32); elsewhere give the monitor and an ROI instead.
"""

from __future__ import annotations

import sys

import numpy as np

from capture_agent.resize import FrameProcessor
from capture_agent.sources.base import CapturedFrame, FrameSource
from protocol.clock_now import now_ns
from protocol.errors import UsageError


def window_rect(title: str) -> dict[str, int]:
    """The screen rectangle of the top-level window whose title contains ``title`` (Windows)."""
    if sys.platform != "win32":
        raise UsageError("window capture by title works on Windows only; use screen[:MONITOR] with --roi")
    import ctypes
    from ctypes import wintypes

    user32 = ctypes.windll.user32  # type: ignore[attr-defined]
    found: list[int] = []

    @ctypes.WINFUNCTYPE(wintypes.BOOL, wintypes.HWND, wintypes.LPARAM)
    def _each(hwnd, _):
        n = user32.GetWindowTextLengthW(hwnd)
        if n and user32.IsWindowVisible(hwnd):
            buf = ctypes.create_unicode_buffer(n + 1)
            user32.GetWindowTextW(hwnd, buf, n + 1)
            if title.lower() in buf.value.lower():
                found.append(hwnd)
        return True

    user32.EnumWindows(_each, 0)
    if not found:
        raise UsageError(f"no visible window with {title!r} in its title")
    rect = wintypes.RECT()
    user32.GetWindowRect(found[0], ctypes.byref(rect))
    return {"left": rect.left, "top": rect.top, "width": rect.right - rect.left, "height": rect.bottom - rect.top}


class ScreenSource(FrameSource):
    name = "screen"

    def __init__(
        self,
        processor: FrameProcessor,
        monitor: int = 1,
        window: str | None = None,
        rate_hz: float | None = 60.0,
        backend: str = "auto",
    ):
        super().__init__(processor, rate_hz or 60.0)
        self.monitor, self.window = monitor, window
        self._dxcam = None
        self._mss = None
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
            if window is not None:
                self._region = window_rect(window)
            else:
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
            shot = self._mss.grab(self._region)
            small = self.processor(np.asarray(shot), out, bgr=True)  # BGRA
        self._index += 1
        return CapturedFrame(small, t, self._index)

    def close(self) -> None:
        if self._mss is not None:
            self._mss.close()
            self._mss = None
        if self._dxcam is not None:
            self._dxcam.release()
            self._dxcam = None
