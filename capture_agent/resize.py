"""Crop to a region of interest and shrink to the model input with area quality, fast.

``cv2.resize(..., INTER_AREA)`` costs ≈ 3–4 ms for 1280×720 → 200×66 because the factors
(6.4, 10.9) are not integers and OpenCV falls back to its generic area path. Area resampling
by an *integer* factor, and bilinear resampling by *exactly* ½ (which is a 2×2 box mean), are
fast paths. So the plan per axis is:

1. halve (exact 2-tap box) while the linear step that follows stays mild,
2. a mild bilinear step (factor < 1.25) onto an integer multiple ``k`` of the target,
3. an integer-factor k-box mean onto the target (a box blur sampled at each block's anchor:
   bit-identical to INTER_AREA by an integer factor, whose generic path costs twice as much).

For 1280×720 → 200×66 that is 640×360 → 600×330 → 200×66: ≈ 0.5–0.9 ms instead of ≈ 3–4 ms,
mean absolute difference from the exact INTER_AREA result ≈ 0.5 grey level (max ≈ 10) — see
benchmarks/bench_agent.py, which measures both in the same run.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MAX_LINEAR_FACTOR = 1.25
# Resize a frame larger than this in horizontal bands, one after the other, so that each band's
# source rows and its intermediates stay in a core's L2 (4 MB here): a 1280×720 frame (2.7 MB) and
# its intermediates (1.9 MB) did not fit, two bands do — p50 −18 %, p99 −20 % on fresh frames
# paced at 60 Hz, the same pixels.
BAND_BYTES = 1_500_000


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


def parse_size(text: str) -> tuple[int, int]:
    """``WxH`` → (width, height)."""
    try:
        w, h = (int(p) for p in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"size {text!r} is not WIDTHxHEIGHT (e.g. 200x66)") from None
    if not (0 < w <= 8192 and 0 < h <= 8192):
        raise ValueError(f"size {text!r} out of range")
    return w, h


def _axis_plan(src: int, dst: int) -> tuple[int, int, int]:
    """(halvings, intermediate size, integer factor k) for one axis; (0, 0, 0) = no fast plan.

    Most halvings such that the bilinear step stays mild (≤ MAX_LINEAR_FACTOR) and the final
    box is at least 2 wide (so the last stage still integrates, as area resampling does).
    """
    if src <= dst:
        return 0, dst, 1
    best: tuple[int, int, int] | None = None
    n, size = 0, src
    while size >= dst:
        k = size // dst
        if size / (dst * k) <= MAX_LINEAR_FACTOR and (k >= 2 or best is None):
            best = (n, dst * k, k)
        if size // 2 < 2 * dst:  # halving again would leave k < 2
            break
        n += 1
        size //= 2
    return best or (0, 0, 0)


def _band_count(nbytes: int, src_h: int, dst_h: int, halvings: int, band_bytes: int) -> int:
    """Fewest horizontal bands of at most ``band_bytes`` each that resize to exactly what the whole
    frame does: each band's output rows, source rows and halved rows must be whole, so every stage
    of the plan (2×2 box, bilinear, k-box) sees the same rows and weights as it would in one pass."""
    need = -(-nbytes // band_bytes)
    ok = [n for n in range(1, dst_h + 1) if dst_h % n == 0 and src_h % (n * 2**halvings) == 0]
    return next((n for n in ok if n >= need), ok[-1])  # else as many as divide evenly (1 always does)


class AreaResizer:
    """Reusable plan for one (source ROI size → target size) pair; call it per frame."""

    def __init__(
        self,
        src_size: tuple[int, int],
        dst_size: tuple[int, int],
        method: str = "fast",
        band_bytes: int | None = BAND_BYTES,
    ):
        import cv2

        self._cv2 = cv2
        self.src_size, self.dst_size, self.method = src_size, dst_size, method
        if method not in ("fast", "area", "linear"):
            raise ValueError(f"resize method {method!r} is not fast, area or linear")
        (sw, sh), (dw, dh) = src_size, dst_size
        self._nx, self._ix, self._kx = _axis_plan(sw, dw)
        self._ny, self._iy, self._ky = _axis_plan(sh, dh)
        self._generic = self._kx == 0 or self._ky == 0 or sw < dw or sh < dh
        self._bands, self._band = 1, None
        if method == "fast" and not self._generic and band_bytes:
            self._bands = _band_count(sw * sh * 3, sh, dh, self._ny, band_bytes)
            if self._bands > 1:
                self._band = AreaResizer((sw, sh // self._bands), (dw, dh // self._bands), method, None)

    def describe(self) -> str:
        if self.method != "fast":
            return f"cv2 INTER_{self.method.upper()} {self.src_size} → {self.dst_size}"
        if self._generic:
            return f"cv2 INTER_AREA {self.src_size} → {self.dst_size} (no fast plan)"
        return (
            f"halve x{self._nx}/y{self._ny}, bilinear → {self._ix}x{self._iy}, "
            f"area ÷{self._kx}x{self._ky} → {self.dst_size[0]}x{self.dst_size[1]}"
            + (f", in {self._bands} bands" if self._bands > 1 else "")
        )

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
        if self.method == "area" or self._generic:
            return cv2.resize(image, (dw, dh), dst=out, interpolation=cv2.INTER_AREA)
        if self._band is not None and image.shape[0] == self.src_size[1] and image.shape[1] == self.src_size[0]:
            if out is None:
                out = np.empty((dh, dw, *image.shape[2:]), image.dtype)
            bh, oh = image.shape[0] // self._bands, dh // self._bands
            for b in range(self._bands):
                self._band(image[b * bh : (b + 1) * bh], out[b * oh : (b + 1) * oh])
            return out
        img = image
        nx, ny = self._nx, self._ny
        while nx or ny:
            fx, fy = (0.5 if nx else 1.0), (0.5 if ny else 1.0)
            w = img.shape[1] // 2 if nx else img.shape[1]
            h = img.shape[0] // 2 if ny else img.shape[0]
            if (img.shape[1] % 2 and nx) or (img.shape[0] % 2 and ny):  # odd size: drop the last column/row
                img = img[: h * 2 if ny else img.shape[0], : w * 2 if nx else img.shape[1]]
            img = cv2.resize(img, (w, h), interpolation=cv2.INTER_LINEAR, fx=fx, fy=fy)
            nx, ny = max(0, nx - 1), max(0, ny - 1)
        if img.shape[1] != self._ix or img.shape[0] != self._iy:
            img = cv2.resize(img, (self._ix, self._iy), interpolation=cv2.INTER_LINEAR)
        # the k-box mean: a box blur sampled at every box's anchor gives exactly the mean of each
        # kx×ky block (bit-identical to INTER_AREA by an integer factor) in about half the time —
        # OpenCV's integer-factor area path has SIMD only for ÷2, its running-sum blur has it always
        kx, ky = self._kx, self._ky
        box = cv2.blur(img, (kx, ky)) if kx > 1 or ky > 1 else img
        res = box[ky // 2 :: ky, kx // 2 :: kx]
        if out is None:
            return np.ascontiguousarray(res)
        np.copyto(out, res)
        return out


class FrameProcessor:
    """ROI crop + area resize + colour order fix-up, done once at the source."""

    def __init__(self, dst_size: tuple[int, int], roi: Roi | None = None, method: str = "fast"):
        self.dst_size, self.roi, self.method = dst_size, roi, method
        self._resizer: AreaResizer | None = None
        self._src: tuple[int, int] | None = None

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
