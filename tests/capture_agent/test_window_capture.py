"""Window capture by client area: the geometry on every OS, the tracker at the window-system boundary.

user32 itself runs only on Windows (not here): ``ScriptedWindows`` stands at the boundary the tracker
talks to (find by title, client area now) and plays what a user does — move, resize, minimise, close
and restart the game — so what the grabs follow is checked without a Windows desktop."""

from __future__ import annotations

import sys

import pytest
from hypothesis import given
from hypothesis import strategies as st

from capture_agent.sources.window import Rect, WindowTracker, clip_to_desktop, grab_region
from protocol.errors import UsageError

coords = st.integers(-4000, 8000)
sizes = st.integers(1, 4000)
rects = st.builds(Rect, coords, coords, sizes, sizes)


def _overlap_1d(a0: int, a1: int, b0: int, b1: int) -> int:
    return max(0, min(a1, b1) - max(a0, b0))


@given(rects, rects)
def test_clipping_keeps_exactly_the_overlap(a: Rect, b: Rect):
    got = clip_to_desktop(a, b)
    area = _overlap_1d(a.left, a.right, b.left, b.right) * _overlap_1d(a.top, a.bottom, b.top, b.bottom)
    if area == 0:
        assert got is None
        return
    assert got.width * got.height == area
    for r in (a, b):  # inside both
        assert r.left <= got.left and got.right <= r.right and r.top <= got.top and got.bottom <= r.bottom


class ScriptedWindows:
    """A desktop with one game window that the test moves, resizes, minimises, closes and reopens."""

    def __init__(self, title: str, rect: Rect):
        self.windows: dict[int, tuple[str, Rect]] = {7: (title, rect)}
        self.minimised: set[int] = set()
        self.next_handle = 8

    def find(self, title: str) -> int | None:
        return next((h for h, (t, _) in self.windows.items() if title.lower() in t.lower()), None)

    def client_area(self, handle: int) -> Rect | None:
        if handle not in self.windows or handle in self.minimised:
            return None
        return self.windows[handle][1]

    def move(self, handle: int, rect: Rect) -> None:
        self.windows[handle] = (self.windows[handle][0], rect)

    def restart(self, title: str, rect: Rect) -> int:
        self.windows.clear()
        handle, self.next_handle = self.next_handle, self.next_handle + 1
        self.windows[handle] = (title, rect)
        return handle


DESKTOP = Rect(0, 0, 3840, 1080)  # two 1920×1080 monitors side by side


def test_the_grab_follows_the_client_area_through_moves_resizes_and_a_restart():
    windows = ScriptedWindows("F1 25 (DirectX 12)", Rect(100, 80, 1280, 720))
    tracker = WindowTracker("f1 25", windows)  # title match ignores case
    assert grab_region(tracker, DESKTOP) == {"left": 100, "top": 80, "width": 1280, "height": 720}
    windows.move(7, Rect(2000, 200, 1280, 720))  # dragged to the second monitor
    assert grab_region(tracker, DESKTOP) == {"left": 2000, "top": 200, "width": 1280, "height": 720}
    windows.move(7, Rect(2000, 200, 1600, 900))  # resized
    assert grab_region(tracker, DESKTOP)["width"] == 1600
    windows.move(7, Rect(3000, -100, 1600, 900))  # partly off the desktop: only the visible part
    assert grab_region(tracker, DESKTOP) == {"left": 3000, "top": 0, "width": 840, "height": 800}
    assert tracker.moves == 3
    windows.minimised.add(7)
    assert grab_region(tracker, DESKTOP) is None  # nothing to grab; no stale rectangle
    windows.minimised.clear()
    assert grab_region(tracker, DESKTOP)["left"] == 3000
    new = windows.restart("F1 25 (DirectX 12)", Rect(0, 0, 1920, 1080))  # the game restarted: a new window
    assert grab_region(tracker, DESKTOP) == {"left": 0, "top": 0, "width": 1920, "height": 1080}
    assert tracker.handle == new
    windows.move(new, Rect(-5000, 0, 1920, 1080))  # entirely off every monitor
    assert grab_region(tracker, DESKTOP) is None


def test_no_such_window_is_a_clear_error():
    with pytest.raises(UsageError, match="no visible window with 'Forza'"):
        WindowTracker("Forza", ScriptedWindows("F1 25", Rect(0, 0, 10, 10)))


@pytest.mark.skipif(sys.platform == "win32", reason="the refusal is for the other systems")
def test_window_capture_elsewhere_than_windows_says_what_to_use():
    from capture_agent.sources.window import Win32Windows

    with pytest.raises(UsageError, match="Windows only; use screen"):
        Win32Windows()
