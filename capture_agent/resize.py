"""Crop to a region of interest and shrink to the model input with area quality, fast.

``cv2.resize(..., INTER_AREA)`` costs ≈ 2 ms (one thread) for 1280×720 → 200×66 because the
factors (6.4, 10.9) are not integers and OpenCV falls back to its generic area path. Area
resampling averages each output pixel's f×f block of source pixels; the plan gets the same low-pass
from fast paths:

1. halve (bilinear by exactly ½ is the exact 2×2 box mean, OpenCV's fastest shrink) while the
   factor left on an axis is still ≥ 4,
2. a box blur of odd width k per axis (OpenCV's running-sum blur, SIMD) with k chosen so that the
   blur and the bilinear step after it spread a pixel as widely as an f-wide area block does
   (equal variance: (k² − 1)/12 + 1/6 ≈ f²/12; for an odd integer f it is exactly INTER_AREA),
3. bilinear sampling at the area blocks' centres onto the target.

For 1280×720 → 200×66 that is 640×360 → box 3×5 → 200×66: ≈ 0.4 ms on one core instead of ≈ 2 ms
(the former halve → bilinear onto 600×330 → 3×5 block mean cost ≈ 0.7 ms, its bilinear step
writing 600×330 pixels), mean absolute difference from the exact INTER_AREA result ≈ 0.6 grey
levels (plain bilinear: 8–12) — benchmarks/bench_agent.py measures both in the same run.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

HALVE_WHILE_FACTOR = 6.0


@dataclass(frozen=True, slots=True)
class Roi:
    """Region of interest in source pixels: x, y of the top-left corner, width, height."""

    x: int
    y: int
    width: int
    height: int

    @classmethod
    def parse(cls, text: str) -> Roi:
        """``X,Y,W,H`` (pixels) → Roi; raises ValueError naming the problem."""
        parts = text.replace("x", ",").split(",")
        try:
            x, y, w, h = (int(p) for p in parts)
        except ValueError:
            raise ValueError(f"ROI {text!r} is not X,Y,W,H in pixels (e.g. 0,180,1280,420)") from None
        if x < 0 or y < 0 or w <= 0 or h <= 0:
            raise ValueError(f"ROI {text!r}: x, y must be ≥ 0 and width, height > 0")
        return cls(x, y, w, h)

    def clip(self, width: int, height: int) -> Roi:
        if self.x + self.width > width or self.y + self.height > height:
            raise ValueError(f"ROI {self} does not fit in a {width}x{height} source")
        return self


def _box_width(factor: float) -> int:
    """The odd box width nearest the shrink factor left after halving (a centred box needs odd)."""
    return 2 * round((factor - 1) / 2) + 1


class AreaResizer:
    """Reusable plan for one (source ROI size → target size) pair; call it per frame.

    It keeps its intermediate images between calls (one caller at a time): a fresh 0.7 MB array
    per stage cost up to 0.2 ms of page faults on a 60 Hz capture loop, more than the blur itself.
    """

    def __init__(self, src_size: tuple[int, int], dst_size: tuple[int, int], method: str = "fast"):
        import cv2

        self._cv2 = cv2
        self.src_size, self.dst_size, self.method = src_size, dst_size, method
        if method not in ("fast", "area", "linear"):
            raise ValueError(f"resize method {method!r} is not fast, area or linear")
        (sw, sh), (dw, dh) = src_size, dst_size
        fx, fy = sw / dw, sh / dh
        # below 2× on an axis there is little to save, and a blur narrower than 3 cannot be centred
        self._generic = min(fx, fy) < 2
        self._halved_sizes: list[tuple[int, int]] = []  # (w, h) after each halving
        while min(fx, fy) >= HALVE_WHILE_FACTOR:
            sw, sh, fx, fy = sw // 2, sh // 2, fx / 2, fy / 2
            self._halved_sizes.append((sw, sh))
        self.halvings, self._halved = len(self._halved_sizes), (sw, sh)
        self.box = (_box_width(fx), _box_width(fy))
        # target pixel x → its centre in the halved image, (x + ½)·a − ½ with a = the source's
        # size / the target's / 2^n: a halved pixel i is the box of source pixels s·i … s·i + s − 1
        # (s = 2^n; an odd size dropped its last ones), so the source size, not the halved one
        s = 1 << self.halvings
        ax, ay = src_size[0] / dw / s, src_size[1] / dh / s
        self._to_halved = np.array([[ax, 0.0, 0.5 * ax - 0.5], [0.0, ay, 0.5 * ay - 0.5]])
        self._buffers: dict[tuple[int, np.dtype], list[np.ndarray]] = {}

    def _stage_buffers(self, image: np.ndarray) -> list[np.ndarray]:
        """The halved images, then the blurred one, for this image's channels and type."""
        key = (image.shape[2] if image.ndim == 3 else 0, image.dtype)
        bufs = self._buffers.get(key)
        if bufs is None:
            sizes = [*self._halved_sizes, self._halved]
            bufs = [np.empty((h, w, *image.shape[2:]), image.dtype) for w, h in sizes]
            self._buffers[key] = bufs
        return bufs

    def describe(self) -> str:
        if self.method != "fast":
            return f"cv2 INTER_{self.method.upper()} {self.src_size} → {self.dst_size}"
        if self._generic:
            return f"cv2 INTER_AREA {self.src_size} → {self.dst_size} (under 2×: no fast plan)"
        (hw, hh), (dw, dh) = self._halved, self.dst_size
        return f"halve ×{self.halvings} → {hw}x{hh}, box {self.box[0]}x{self.box[1]}, bilinear → {dw}x{dh}"

    def __call__(self, image: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        cv2 = self._cv2
        dw, dh = self.dst_size
        if image.shape[1] == dw and image.shape[0] == dh:
            if out is None:
                return image.copy()
            np.copyto(out, image)
            return out
        if self.method == "linear":
            return cv2.resize(image, (dw, dh), dst=out, interpolation=cv2.INTER_LINEAR)
        if self.method == "area" or self._generic or (image.shape[1], image.shape[0]) != self.src_size:
            return cv2.resize(image, (dw, dh), dst=out, interpolation=cv2.INTER_AREA)
        stages = self._stage_buffers(image)
        img = image
        for half in stages[:-1]:  # an odd size drops its last column/row: an exact 2×2 box
            h, w = half.shape[:2]
            cv2.resize(img[: 2 * h, : 2 * w], (w, h), dst=half, fx=0.5, fy=0.5, interpolation=cv2.INTER_LINEAR)
            img = half
        if self.box != (1, 1):
            img = cv2.blur(img, self.box, dst=stages[-1])
        return cv2.warpAffine(
            img,
            self._to_halved,
            (dw, dh),
            dst=out,
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_REPLICATE,
        )


class FrameProcessor:
    """ROI crop + area resize + colour order fix-up, done once at the source."""

    def __init__(self, dst_size: tuple[int, int], roi: Roi | None = None, method: str = "fast"):
        self.dst_size, self.roi, self.method = dst_size, roi, method
        self._resizer: AreaResizer | None = None
        self._src: tuple[int, int] | None = None
        # called with (width, height) of each new source size when there is no ROI (the agent warns
        # about a squeezed aspect); off the per-frame path: only when the size changes
        self.on_uncropped_size: Callable[[int, int], None] | None = None

    def crop(self, image: np.ndarray) -> np.ndarray:
        if self.roi is None:
            return image
        r = self.roi.clip(image.shape[1], image.shape[0])
        return image[r.y : r.y + r.height, r.x : r.x + r.width]

    def __call__(self, image: np.ndarray, out: np.ndarray | None = None, bgr: bool = False) -> np.ndarray:
        """Source image (H×W×3 RGB, or BGR/BGRA with ``bgr=True``) → target-size RGB uint8."""
        img = self.crop(image)
        size = (img.shape[1], img.shape[0])
        if self._resizer is None or size != self._src:
            self._resizer = AreaResizer(size, self.dst_size, self.method)
            self._src = size
            if self.roi is None and self.on_uncropped_size is not None:
                self.on_uncropped_size(*size)
        if bgr or img.shape[2] == 4:
            import cv2

            small = self._resizer(img)
            code = cv2.COLOR_BGRA2RGB if small.shape[2] == 4 else cv2.COLOR_BGR2RGB
            res = cv2.cvtColor(small, code, dst=out)
        else:
            res = self._resizer(img, out)
        if out is not None and res is not out:  # OpenCV reallocated (shape/type mismatch): honour ``out``
            np.copyto(out, res)
            return out
        return res

    def describe(self) -> str:
        return self._resizer.describe() if self._resizer else f"→ {self.dst_size[0]}x{self.dst_size[1]}"
