"""A game window's client area, followed while it moves or resizes, mapped onto what the grabbers take.

The title bar and borders are not the game's picture, and a window that moves would leave a fixed
rectangle grabbing the desktop: so the client area (``GetClientRect`` + ``ClientToScreen``, in
physical pixels under per-monitor DPI awareness) is asked for on every grab — two user32 calls,
microseconds — and the grab follows it, with mss (desktop coordinates), clipped to the virtual
desktop (mss refuses regions beyond it).

Only the user32 part is Windows-only; the geometry is plain functions, tested on every OS.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import Protocol

from protocol.errors import UsageError


@dataclass(frozen=True)
class Rect:
    """A rectangle in desktop (virtual-screen) pixels: left/top inclusive, width × height."""

    left: int
    top: int
    width: int
    height: int

    @property
    def right(self) -> int:
        return self.left + self.width

    @property
    def bottom(self) -> int:
        return self.top + self.height

    def intersect(self, other: Rect) -> Rect | None:
        left, top = max(self.left, other.left), max(self.top, other.top)
        right, bottom = min(self.right, other.right), min(self.bottom, other.bottom)
        if right <= left or bottom <= top:
            return None
        return Rect(left, top, right - left, bottom - top)

    def as_mss(self) -> dict[str, int]:
        return {"left": self.left, "top": self.top, "width": self.width, "height": self.height}


def clip_to_desktop(client: Rect, desktop: Rect) -> Rect | None:
    """The part of the client area that mss can grab (it refuses regions off the virtual desktop)."""
    return client.intersect(desktop)


def grab_region(tracker: WindowTracker, desktop: Rect) -> dict[str, int] | None:
    """The mss region of the window's visible client area now; None while there is nothing to grab."""
    area = tracker.area()
    visible = clip_to_desktop(area, desktop) if area is not None else None
    return visible.as_mss() if visible is not None else None


class WindowSystem(Protocol):
    """What the tracker needs from the OS: find a window by title, and its client area now."""

    def find(self, title: str) -> int | None: ...

    def client_area(self, handle: int) -> Rect | None:
        """None while the window is minimised or gone."""
        ...


class WindowTracker:
    """The client area of the first visible window whose title contains ``title``, asked anew per grab.

    A window that closes is looked for again by title (the game restarted), so capture resumes by
    itself; ``moves`` counts the changes of position or size that were followed."""

    def __init__(self, title: str, system: WindowSystem | None = None):
        self.title = title
        self.system = system if system is not None else Win32Windows()
        self.handle = self.system.find(title)
        if self.handle is None:
            raise UsageError(f"no visible window with {title!r} in its title (is the game running, not minimised?)")
        self.last: Rect | None = None
        self.moves = 0

    def area(self) -> Rect | None:
        rect = self.system.client_area(self.handle) if self.handle is not None else None
        if rect is None:  # minimised, or closed: a restarted game has a new window of the same title
            self.handle = self.system.find(self.title)
            rect = self.system.client_area(self.handle) if self.handle is not None else None
        if rect is not None and self.last is not None and rect != self.last:
            self.moves += 1
        if rect is not None:
            self.last = rect
        return rect


class Win32Windows:
    """user32 through ctypes (no pywin32): EnumWindows by title, GetClientRect + ClientToScreen."""

    def __init__(self) -> None:
        if sys.platform != "win32":
            raise UsageError("window capture by title works on Windows only; use screen[:MONITOR] with --roi")
        import ctypes
        from ctypes import wintypes

        self._ct, self._wt = ctypes, wintypes
        self._user32 = ctypes.windll.user32  # type: ignore[attr-defined]
        # physical pixels on every monitor (else a 150 % monitor reports scaled rectangles that miss the game)
        try:
            self._user32.SetProcessDpiAwarenessContext(ctypes.c_void_p(-4))  # PER_MONITOR_AWARE_V2
        except AttributeError:  # before Windows 10 1703
            self._user32.SetProcessDPIAware()

    def find(self, title: str) -> int | None:
        ct, wt, user32 = self._ct, self._wt, self._user32
        found: list[int] = []

        @ct.WINFUNCTYPE(wt.BOOL, wt.HWND, wt.LPARAM)
        def each(hwnd, _):
            n = user32.GetWindowTextLengthW(hwnd)
            if n and user32.IsWindowVisible(hwnd):
                buf = ct.create_unicode_buffer(n + 1)
                user32.GetWindowTextW(hwnd, buf, n + 1)
                if title.lower() in buf.value.lower():
                    found.append(hwnd)
                    return False  # stop at the first
            return True

        user32.EnumWindows(each, 0)
        return found[0] if found else None

    def client_area(self, handle: int) -> Rect | None:
        ct, wt, user32 = self._ct, self._wt, self._user32
        if not user32.IsWindow(handle) or user32.IsIconic(handle):
            return None
        rect, origin = wt.RECT(), wt.POINT(0, 0)
        if not user32.GetClientRect(handle, ct.byref(rect)) or not user32.ClientToScreen(handle, ct.byref(origin)):
            return None
        if rect.right <= 0 or rect.bottom <= 0:
            return None
        return Rect(origin.x, origin.y, rect.right, rect.bottom)
