"""Frames from a video file (cv2.VideoCapture) or an image folder, paced in real time."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from capture_agent.resize import FrameProcessor
from capture_agent.sources.base import CapturedFrame, FrameSource
from protocol.clock_now import now_ns
from protocol.errors import UsageError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".webp")


class VideoSource(FrameSource):
    name = "video"

    def __init__(self, path: str | Path, processor: FrameProcessor, rate_hz: float | None = None, loop: bool = False):
        import cv2

        self.path = Path(path)
        if not self.path.is_file():
            raise UsageError(f"no video file at {self.path}")
        # a file FFmpeg cannot read is our one-line error, without OpenCV's and FFmpeg's own lines
        # beside it (FFmpeg reads its level when first used; -8 = quiet)
        os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
        level = cv2.utils.logging.getLogLevel()
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
        try:
            self._cap = cv2.VideoCapture(str(self.path))
        finally:
            cv2.utils.logging.setLogLevel(level)
        if not self._cap.isOpened():
            raise UsageError(f"cannot open {self.path} as a video")
        fps = self._cap.get(cv2.CAP_PROP_FPS) or 0.0
        super().__init__(processor, rate_hz or (fps if fps > 0 else 30.0))
        self.loop = loop
        self._index = 0

    def read(self, timeout_s: float = 1.0, out: np.ndarray | None = None) -> CapturedFrame | None:
        if self.eof:
            return None
        if not self._wait_due(timeout_s):
            return None
        ok, bgr = self._cap.read()
        if not ok and self.loop and self._index:
            import cv2

            self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
            ok, bgr = self._cap.read()
        if not ok:
            self.eof = True
            return None
        t = now_ns()
        self._index += 1
        return CapturedFrame(self.processor(bgr, out, bgr=True), t, self._index)

    def close(self) -> None:
        self._cap.release()


class ImageFolderSource(FrameSource):
    name = "images"

    def __init__(self, folder: str | Path, processor: FrameProcessor, rate_hz: float | None = None, loop: bool = False):
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise UsageError(f"no image folder at {self.folder}")
        self.files = sorted(p for p in self.folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not self.files:
            raise UsageError(f"{self.folder} holds no images ({', '.join(IMAGE_SUFFIXES)})")
        super().__init__(processor, rate_hz or 30.0)
        self.loop = loop
        self._index = 0

    def read(self, timeout_s: float = 1.0, out: np.ndarray | None = None) -> CapturedFrame | None:
        import cv2

        if self.eof:
            return None
        if not self._wait_due(timeout_s):
            return None
        if self._index >= len(self.files):
            if not self.loop:
                self.eof = True
                return None
            self._index = 0
        path = self.files[self._index]
        t = now_ns()
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        self._index += 1
        if bgr is None:
            self.skipped += 1
            return None
        return CapturedFrame(self.processor(bgr, out, bgr=True), t, self._index)
