"""Online clock sync: the game's session time as a linear function of the agent's monotonic clock.

The paper regresses session time against the capture machine's clock with least squares over a
whole session. Here the same regression runs online over a sliding window, made robust:

* **loss** — a regression does not need every sample; gaps only widen the window in time.
* **outliers** — late datagrams (scheduling, a busy receiver) sit off the line; each fit rejects
  residuals beyond ``mad_k`` scaled MADs and refits. Network delay only ever *adds* to the agent
  receive time, so ``mode="envelope"`` additionally shifts the line onto the least-delayed
  samples (an upper envelope in session time); ``mode="robust"`` keeps the centred fit.
* **duplicates** — the game sends several packets per simulation frame with one session time;
  only the first (least delayed) of each is used.
* **a short history** — until the window spans ``min_span_s`` (2 s) the slope is held at 1 and
  only the offset is fitted, so early estimates do not swing with an ill-conditioned slope.
* **a new session** — a changed ``session_uid`` resets at once; a jump in session time (restart,
  pause, flashback) resets once ``confirm`` consecutive samples agree on the new offset, so a
  single wild sample is rejected instead.
* **a hitch** — a game (or the simulator) that stalls and does not catch up loses wall time: its
  session time steps back by tens of ms, too little for a jump. A fit over the window would keep
  the old offset while the old samples are the majority, then blend both (seen: slope 0.989,
  residuals of 60 ms after a 10-minute simulator run). Once ``step_confirm`` consecutive samples sit
  off the line on the same side by more than ``step_k`` noise scales (at least ``step_min_s``) and
  agree with each other, the older samples are shifted by that step: the offset follows at once and
  the slope keeps its long window.

``add`` runs on the telemetry thread and ``estimate`` on the capture thread: the fitted line is
one immutable tuple swapped atomically, so readers never lock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

_NS = 1_000_000_000
_MAD_SCALE = 1.4826  # MAD → standard deviation for normal noise


@dataclass(frozen=True, slots=True)
class _Line:
    ref_ns: int  # agent time origin of x
    a: float  # session time at ref_ns (s)
    b: float  # slope (session s per agent s)
    n: int
    inliers: int
    noise: float = 0.0  # scaled MAD of the inliers' residuals (s)


@dataclass(frozen=True)
class ClockReport:
    """The current fit: ``session_time ≈ intercept + slope · agent_time_s``."""

    slope: float
    intercept: float  # session time (s) at agent monotonic time 0
    r2: float
    n: int  # samples in the window
    inliers: int
    span_s: float  # agent time covered by the window
    residual_ms: dict[str, float] = field(default_factory=dict)  # |residual| percentiles, all samples
    inlier_residual_ms: dict[str, float] = field(default_factory=dict)
    envelope_offset_ms: float = 0.0  # how far the least-delayed samples sit above the centred fit
    session_uid: int | None = None
    resets: int = 0
    rejected: int = 0
    duplicates: int = 0
    steps: int = 0  # offset steps (hitches) absorbed

    def as_dict(self) -> dict:
        return {
            "slope": self.slope,
            "intercept": self.intercept,
            "r2": self.r2,
            "n": self.n,
            "inliers": self.inliers,
            "span_s": self.span_s,
            "residual_ms": self.residual_ms,
            "inlier_residual_ms": self.inlier_residual_ms,
            "envelope_offset_ms": self.envelope_offset_ms,
            "session_uid": self.session_uid,
            "resets": self.resets,
            "rejected": self.rejected,
            "duplicates": self.duplicates,
            "steps": self.steps,
        }


def _percentiles(values: np.ndarray) -> dict[str, float]:
    if values.size == 0:
        return {}
    a = np.abs(values) * 1e3
    p50, p90, p99 = np.percentile(a, [50, 90, 99])
    return {"p50": float(p50), "p90": float(p90), "p99": float(p99), "max": float(a.max())}


def _lsq(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """Least squares y = a + b·x on centred data (stable for large offsets)."""
    mx, my = x.mean(), y.mean()
    dx = x - mx
    sxx = float(dx @ dx)
    b = float(dx @ (y - my)) / sxx if sxx > 0 else 1.0
    return float(my - b * mx), b


def _robust_start(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """A first line that outliers cannot drag: the median slope of the pairs (i, i + n/2) of the
    sorted x, then the median offset. Least squares as the start let one outlier at the end of a
    short window pull the line so far that its own residual stayed within 4 MADs of the others'."""
    h = x.size // 2
    dx = x[h : 2 * h] - x[:h]
    ok = dx > 0
    if not ok.any():
        return _lsq(x, y)
    b = float(np.median((y[h : 2 * h] - y[:h])[ok] / dx[ok]))
    return float(np.median(y - b * x)), b


def robust_fit(
    x: np.ndarray, y: np.ndarray, mad_k: float = 4.0, floor_s: float = 50e-6, iterations: int = 3
) -> tuple[float, float, np.ndarray]:
    """Least squares with iterative rejection of residuals beyond ``mad_k`` scaled MADs, from a
    robust first line (``x`` in increasing order, as a window is: pairs that are not are skipped).

    Returns (a, b, inlier mask). ``floor_s`` keeps an almost noiseless series from rejecting
    everything over sub-µs differences.
    """
    mask = np.ones(x.shape, bool)
    a, b = _robust_start(x, y)
    for _ in range(iterations):
        r = y - (a + b * x)
        med = float(np.median(r[mask]))
        mad = float(np.median(np.abs(r[mask] - med))) * _MAD_SCALE
        new = np.abs(r - med) <= mad_k * max(mad, floor_s)
        if new.sum() < 2:
            break
        settled = np.array_equal(new, mask)
        mask = new
        a, b = _lsq(x[mask], y[mask])
        if settled:
            break
    return a, b, mask


class ClockSync:
    """Online, windowed, robust regression of session time on agent time (see module doc)."""

    def __init__(
        self,
        window_s: float = 60.0,
        max_points: int = 1024,
        refit_every: int = 16,
        mad_k: float = 4.0,
        jump_s: float = 0.5,
        confirm: int = 3,
        mode: Literal["robust", "envelope"] = "robust",
        envelope_quantile: float = 0.9,
        min_span_s: float = 2.0,
        step_confirm: int = 12,
        step_k: float = 8.0,
        step_min_s: float = 0.004,
    ):
        if mode not in ("robust", "envelope"):
            raise ValueError(f"mode {mode!r} is not 'robust' or 'envelope'")
        self.window_s, self.max_points, self.refit_every = window_s, max_points, refit_every
        self.mad_k, self.jump_s, self.confirm, self.mode = mad_k, jump_s, confirm, mode
        self.envelope_quantile, self.min_span_s = envelope_quantile, min_span_s
        self.step_confirm, self.step_k, self.step_min_s = step_confirm, step_k, step_min_s
        self._x = np.zeros(max_points, np.int64)  # agent ns
        self._y = np.zeros(max_points, np.float64)  # session s
        self.resets = 0
        self.rejected = 0
        self.duplicates = 0
        self.steps = 0
        self._clear()
        self.resets = 0

    def _clear(self) -> None:
        self._count = 0
        self._head = 0  # next write index
        self._since_fit = 0
        self._line: _Line | None = None
        self._last: tuple[int, float] | None = None
        self._pending: list[tuple[int, float]] = []
        self._off_line: list[float] = []  # residuals of the latest samples, all off the line on one side
        self.session_uid: int | None = None
        self.resets += 1

    def reset(self) -> None:
        """Forget everything (a new session)."""
        self._clear()

    # ---- feeding ----
    def add(self, agent_time_ns: int, session_time_s: float, session_uid: int | None = None) -> bool:
        """One (receive time, packet session time) pair; returns whether it entered the fit."""
        if not math.isfinite(session_time_s):
            self.rejected += 1
            return False
        if session_uid is not None and self.session_uid is not None and session_uid != self.session_uid:
            self._clear()
        if self.session_uid is None and session_uid is not None:
            self.session_uid = session_uid
        if self._last is not None and session_time_s == self._last[1]:
            self.duplicates += 1  # same game frame, later packet: more delayed, adds nothing
            return False
        predicted = self._predict(agent_time_ns)
        if predicted is not None and abs(session_time_s - predicted) > self.jump_s:
            return self._maybe_jump(agent_time_ns, session_time_s, session_uid)
        self._pending.clear()
        self._append(agent_time_ns, session_time_s)
        if predicted is not None:
            self._watch_for_step(session_time_s - predicted)
        return True

    def _watch_for_step(self, residual: float) -> None:
        """Track the run of latest samples off the line on one side; a long enough run that agrees on
        its offset is a step (module doc): shift the samples before it by that much and refit."""
        line = self._line
        noise = line.noise if line is not None else 0.0
        if abs(residual) <= max(self.step_k * noise, self.step_min_s):
            self._off_line.clear()
            return
        run = self._off_line
        if run and (run[0] > 0) != (residual > 0):
            run.clear()
        run.append(residual)
        if len(run) < self.step_confirm:
            return
        if max(run) - min(run) > max(4 * noise, self.step_min_s / 2):
            del run[0]  # delays that vary (a stall's backlog), not one new offset
            return
        step = float(np.median(run))
        recent = [(self._head - 1 - i) % self.max_points for i in range(len(run))]
        keep = self._y[recent].copy()
        self._y += step
        self._y[recent] = keep
        run.clear()
        self.steps += 1
        self._fit()

    def _predict(self, agent_time_ns: int) -> float | None:
        line = self._line
        if line is not None:
            return line.a + line.b * (agent_time_ns - line.ref_ns) / _NS
        if self._last is not None:  # not fitted yet: slope 1 from the last sample
            return self._last[1] + (agent_time_ns - self._last[0]) / _NS
        return None

    def _maybe_jump(self, x: int, y: float, uid: int | None) -> bool:
        # keep only the candidates that agree with the newest one on the new offset
        newest = y - x / _NS
        self._pending = [(px, py) for px, py in self._pending if abs((py - px / _NS) - newest) <= self.jump_s]
        self._pending.append((x, y))
        if len(self._pending) < self.confirm:
            self.rejected += 1
            return False
        pending = self._pending
        self._clear()
        self.session_uid = uid
        for px, py in pending:
            self._append(px, py)
        return True

    def _append(self, x: int, y: float) -> None:
        self._x[self._head] = x
        self._y[self._head] = y
        self._head = (self._head + 1) % self.max_points
        self._count = min(self._count + 1, self.max_points)
        self._last = (x, y)
        self._since_fit += 1
        line = self._line
        if self._since_fit >= self.refit_every or line is None or line.n < 8:
            self._fit()

    def _window(self) -> tuple[np.ndarray, np.ndarray]:
        n = self._count
        if n < self.max_points:
            x, y = self._x[:n], self._y[:n]
        else:
            x = np.roll(self._x, -self._head)
            y = np.roll(self._y, -self._head)
        keep = x >= x[-1] - int(self.window_s * _NS)
        return x[keep], y[keep]

    def _fit(self) -> None:
        self._since_fit = 0
        x_ns, y = self._window()
        if x_ns.size < 2 or (x_ns[-1] - x_ns[0]) < self.min_span_s * _NS:
            if x_ns.size:  # too short for a trustworthy slope: slope 1 (the game's clock runs at real time)
                ref = int(x_ns[0])
                offsets = y - (x_ns - ref) / _NS
                if self.mode == "envelope":
                    a = float(np.quantile(offsets, self.envelope_quantile))
                else:
                    med = float(np.median(offsets))
                    mad = float(np.median(np.abs(offsets - med))) * _MAD_SCALE
                    keep = np.abs(offsets - med) <= self.mad_k * max(mad, 50e-6)
                    a = float(offsets[keep].mean()) if keep.any() else med
                self._line = _Line(ref, a, 1.0, 1, int(x_ns.size))
            return
        ref = int(x_ns[0])
        x = (x_ns - ref) / _NS
        a, b, mask = robust_fit(x, y, self.mad_k)
        r = y[mask] - (a + b * x[mask])
        noise = float(np.median(np.abs(r - np.median(r)))) * _MAD_SCALE if r.size else 0.0
        if self.mode == "envelope":
            a += float(np.quantile(r, self.envelope_quantile))
        self._line = _Line(ref, a, b, int(x.size), int(mask.sum()), noise)

    # ---- reading ----
    def estimate(self, agent_time_ns: int) -> float | None:
        """Session time (s) at an agent monotonic time, or None before the first sample."""
        line = self._line
        if line is None:
            return None
        return line.a + line.b * (agent_time_ns - line.ref_ns) / _NS

    @property
    def slope(self) -> float | None:
        line = self._line
        return None if line is None else line.b

    @property
    def ready(self) -> bool:
        """True once a slope has been fitted (not just an offset)."""
        line = self._line
        return line is not None and line.n >= 2

    def report(self) -> ClockReport | None:
        """Fit statistics over the current window (refits now), or None with under two samples."""
        if self._count < 2:
            return None
        x_ns, y = self._window()
        ref = int(x_ns[0])
        x = (x_ns - ref) / _NS
        a, b, mask = robust_fit(x, y, self.mad_k)
        r = y - (a + b * x)
        ss_tot = float(((y - y.mean()) ** 2).sum())
        r2 = 1.0 - float((r[mask] ** 2).sum()) / ss_tot if ss_tot > 0 else 1.0
        env = float(np.quantile(r[mask], self.envelope_quantile)) if mask.any() else 0.0
        return ClockReport(
            slope=b,
            intercept=a - b * ref / _NS,
            r2=r2,
            n=int(x.size),
            inliers=int(mask.sum()),
            span_s=float(x[-1]),
            residual_ms=_percentiles(r),
            inlier_residual_ms=_percentiles(r[mask]),
            envelope_offset_ms=env * 1e3,
            session_uid=self.session_uid,
            resets=self.resets,
            rejected=self.rejected,
            duplicates=self.duplicates,
            steps=self.steps,
        )
