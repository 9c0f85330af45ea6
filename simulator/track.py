"""Race tracks: the game's trackfiles, the TUMFTM format and the project's built-in circuit.

Coordinates are the game's ground plane ``(x, z)`` in metres (``y`` is height, up). A track is a
centre line (a closed curve whose arc length is the lap distance, s = 0 on the start line, in the
driving direction) with left/right widths per sample, the two limit polylines, and a racing line.

``load_track(spec)`` takes:
  * a built-in name (``builtin``, ``default``; see ``BUILTIN_TRACKS``);
  * ``procedural:SEED``, a generated circuit, a new one for every whole-number seed (``simulator.procedural``);
  * a TUMFTM centre-line CSV ``x_m,y_m,w_tr_right_m,w_tr_left_m`` (``<name>_track.csv``; a
    ``<name>_raceline.csv`` beside it, ``x_m,y_m``, is used as the racing line when present);
    TUMFTM ``(x, y)`` maps to our ``(x, z)`` (both right-handed seen from above);
  * a trackfile prefix such as ``../shared/data/tracks/f1-game/Australia`` for
    ``<prefix>_innerlimit.track``, ``<prefix>_outerlimit.track`` and (optional)
    ``<prefix>_racingline.track``. Trackfile line 1 is metadata, line 2 the header
    ``"dist","pos_z","pos_x","pos_y","drs","sector"``; the column headed pos_z holds world X and
    the one headed pos_x holds world Z (checked against a real F1 25 capture, see the tests);
    lines starting with ``#`` are comments; loops close implicitly.
Without a given racing line one is computed (minimum curvature within the limits, ``min_curvature_line``).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from protocol.errors import UsageError
from simulator.geometry import ClosedCurve, periodic_interp

BUILTIN_TRACKS = ("builtin", "default", "deepracing-ring")

# Control points of the built-in "DeepRacing Ring" (metres, x right, z up the page seen from above),
# driven counter-clockwise overall: a 1 km main straight, a hairpin, fast sweepers, an esses
# complex, a slow chicane-like sequence and a long fast final bend.
_RING_POINTS = np.array(
    [
        (0, 0),
        (250, 0),
        (500, 0),
        (750, 0),
        (880, -2),
        (945, 15),
        (962, 52),
        (940, 88),
        (890, 100),
        (830, 125),
        (790, 220),
        (780, 300),
        (840, 370),
        (930, 420),
        (980, 510),
        (950, 620),
        (860, 680),
        (740, 690),
        (640, 640),
        (560, 560),
        (470, 540),
        (390, 590),
        (330, 680),
        (240, 720),
        (130, 700),
        (60, 630),
        (40, 540),
        (80, 460),
        (120, 390),
        (90, 320),
        (10, 290),
        (-80, 300),
        (-170, 280),
        (-230, 210),
        (-240, 120),
        (-200, 40),
        (-120, 5),
    ],
    dtype=float,
)
_RING_HALF_WIDTH = 6.5
CAR_HALF_WIDTH = 1.0  # an F1 car is 2.0 m wide
# The racing line keeps the car's footprint this far from the centre of the limit lines: half a car
# plus room for tracking error, so a driver on the line never puts a wheel over a limit.
RACELINE_MARGIN = CAR_HALF_WIDTH + 0.45


@dataclass
class Track:
    """A closed circuit: centre line + widths, limits, racing line (all in the ground plane)."""

    name: str
    source: str
    centre: ClosedCurve
    w_left: np.ndarray  # (N,) metres from the centre to the left limit, per centre sample
    w_right: np.ndarray  # (N,) to the right limit
    raceline: ClosedCurve
    height: np.ndarray = field(default=None)  # type: ignore[assignment]  # (N,) world y per centre sample
    raceline_source: str = "computed"

    def __post_init__(self) -> None:
        if self.height is None:
            self.height = np.zeros(len(self.centre))
        self.left_limit = self.centre.offset(self.w_left)
        self.right_limit = self.centre.offset(-self.w_right)
        # Arc length along the racing line ↔ centre-line progress, for speed profiles and the expert.
        self.raceline_progress = self.centre.project(self.raceline.xy)[0]
        self._inset_lines: dict[float, ClosedCurve] = {}

    @property
    def length(self) -> float:
        return self.centre.length

    def progress(self, points: np.ndarray) -> np.ndarray:
        """Lap distance (centre-line arc length, m) of each ``(x, z)`` point."""
        return self.centre.project(points)[0]

    def lateral_offset(self, points: np.ndarray) -> np.ndarray:
        """Signed distance from the centre line (+left of the driving direction)."""
        return self.centre.project(points)[1]

    def widths_at(self, s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        i = self.centre.index(s)
        return self.w_left[i], self.w_right[i]

    def distance_outside(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """How far each point (grown by ``margin`` m) lies beyond the nearer limit; 0 inside."""
        _, lat, idx = self.centre.project(points)
        out = np.maximum(lat + margin - self.w_left[idx], -lat + margin - self.w_right[idx])
        return np.maximum(out, 0.0)

    def inset_raceline(self, extra_margin_m: float) -> ClosedCurve:
        """The racing line kept ``extra_margin_m`` further inside the limits: the line to teach a
        driver whose own path error would eat the racing line's margin. Even perfect predictions
        through the model's controller leave only ~0.15 m at the built-in circuit's fast exits,
        where learned models run 0.1–0.5 m wide. Computed lines are recomputed with the larger
        margin; lines from a file are pushed inside."""
        if extra_margin_m <= 0:
            return self.raceline
        if extra_margin_m not in self._inset_lines:
            margin = RACELINE_MARGIN + extra_margin_m
            if self.raceline_source == "computed":
                line = min_curvature_line(self.centre, self.w_left, self.w_right, margin)
            else:
                line = line_from_points(self.centre, self.raceline.xy, self.w_left, self.w_right, margin)[0]
            self._inset_lines[extra_margin_m] = line
        return self._inset_lines[extra_margin_m]

    def raceline_distance(self, points: np.ndarray) -> np.ndarray:
        return self.raceline.distance(points)

    def height_at(self, s: np.ndarray | float) -> np.ndarray:
        return self.height[self.centre.index(s)]

    def start_pose(self) -> tuple[np.ndarray, float]:
        """A start on the racing line at the start line: ((x, z), heading rad)."""
        _, _, i = self.raceline.project(self.centre.xy[:1])
        i = int(i[0])
        return self.raceline.xy[i].copy(), float(self.raceline.heading[i])


def min_curvature_line(
    centre: ClosedCurve, w_left: np.ndarray, w_right: np.ndarray, margin: float, iterations: int = 4000
) -> ClosedCurve:
    """A racing line of (approximately) minimum curvature within the limits less ``margin``.

    Lateral offsets α_i of the centre samples minimise the squared second differences of the
    shifted points — a bound-constrained quadratic on a ~4 m grid.
    """
    from scipy import sparse

    step = max(1, round(4.0 / centre.ds))
    idx = np.arange(0, len(centre), step)
    n = len(idx)
    c, nrm = centre.xy[idx], centre.normal[idx]
    lo = -w_right[idx] + margin
    hi = w_left[idx] - margin
    mid = 0.5 * (lo + hi)
    lo, hi = np.minimum(lo, mid), np.maximum(hi, mid)
    d2 = sparse.diags([np.ones(n - 1), -2 * np.ones(n), np.ones(n - 1)], [-1, 0, 1], format="lil")
    d2[0, n - 1] = 1.0
    d2[n - 1, 0] = 1.0
    d2 = d2.tocsr()
    a = sparse.vstack([d2 @ sparse.diags(nrm[:, 0]), d2 @ sparse.diags(nrm[:, 1])]).tocsr()
    b = -np.concatenate([d2 @ c[:, 0], d2 @ c[:, 1]])
    # Accelerated projected gradient (FISTA): the Lipschitz constant of ∇|Ax−b|² is ≤ 2·16 because
    # the second-difference operator has norm ≤ 4 and the normals are unit vectors.
    step_size = 1.0 / 32.0
    x = np.clip(np.zeros(n), lo, hi)
    y, t = x.copy(), 1.0
    for _ in range(iterations):
        grad = 2.0 * (a.T @ (a @ y - b))
        x_new = np.clip(y - step_size * grad, lo, hi)
        t_new = 0.5 * (1.0 + np.sqrt(1.0 + 4.0 * t * t))
        y = x_new + ((t - 1.0) / t_new) * (x_new - x)
        x, t = x_new, t_new
    from scipy.interpolate import CubicSpline

    spline = CubicSpline(np.append(centre.s[idx], centre.length), np.append(x, x[0]), bc_type="periodic")
    alpha = np.clip(spline(centre.s), -w_right + margin, w_left - margin)
    return ClosedCurve(centre.offset(alpha), ds=1.0, smoothing=0.0)


def _smooth_loop(x: np.ndarray, half_window: int, passes: int = 2) -> np.ndarray:
    """Moving average on a periodic signal (``passes`` box filters ≈ a smooth bell)."""
    if half_window < 1:
        return x
    k = half_window
    box = np.ones(2 * k + 1) / (2 * k + 1)
    for _ in range(passes):
        x = np.convolve(np.concatenate([x[-k:], x, x[:k]]), box, mode="valid")
    return x


def line_from_points(
    centre: ClosedCurve,
    points: np.ndarray,
    w_left: np.ndarray,
    w_right: np.ndarray,
    margin: float,
    smoothing: float = 0.0,
) -> tuple[ClosedCurve, float]:
    """A racing line from recorded points, pushed inside the limits less ``margin`` where it strays
    (the game's lines ride the kerbs) and then lightly smoothed; returns the line and the largest
    push (m)."""
    from scipy.ndimage import maximum_filter1d, minimum_filter1d

    line = ClosedCurve(points, smoothing=smoothing)
    first = 0.0
    for it in range(8):  # push, smooth, check again (the smoothing may give back a few cm)
        _, lat, idx = centre.project(line.xy)
        hi = w_left[idx] - margin
        lo = -w_right[idx] + margin
        shift = np.clip(lat, np.minimum(lo, hi), np.maximum(lo, hi)) - lat
        worst = float(np.abs(shift).max())
        if it == 0:
            first = worst
        if worst <= 0.01:
            break
        # Spread each push over ±40 m so the pushed line stays smooth, never pushing less than needed
        # (plus 15 cm so the smoothing does not take it back).
        shift = np.where(shift > 0, shift + 0.15, np.where(shift < 0, shift - 0.15, 0.0))
        k = max(1, round(40.0 / line.ds))
        kernel = np.hanning(2 * k + 1)
        kernel /= kernel.sum()
        pos = maximum_filter1d(np.maximum(shift, 0.0), size=k, mode="wrap")
        neg = minimum_filter1d(np.minimum(shift, 0.0), size=k, mode="wrap")
        pos = np.convolve(np.concatenate([pos[-k:], pos, pos[:k]]), kernel, mode="valid")
        neg = np.convolve(np.concatenate([neg[-k:], neg, neg[:k]]), kernel, mode="valid")
        push = np.maximum(pos, np.maximum(shift, 0.0)) + np.minimum(neg, np.minimum(shift, 0.0))
        line = ClosedCurve(line.xy + centre.normal[idx] * push[:, None], ds=1.0, smoothing=0.002)
    return line, first


# ---------------------------------------------------------------------------------------- loaders


def read_trackfile(path: Path) -> np.ndarray:
    """Rows of a game trackfile as (dist, world_x, world_z, world_y) (see module docstring)."""
    rows = []
    with open(path, encoding="utf-8", errors="replace") as fh:
        lines = fh.read().splitlines()
    if len(lines) < 3:
        raise UsageError(f"{path}: not a trackfile (fewer than 3 lines)")
    header = [h.strip().strip('"') for h in lines[1].split(",")]
    try:
        c_dist, c_x, c_z, c_y = (header.index(h) for h in ("dist", "pos_z", "pos_x", "pos_y"))
    except ValueError as exc:
        raise UsageError(f"{path}: header {lines[1]!r} lacks dist,pos_z,pos_x,pos_y") from exc
    for n, line in enumerate(lines[2:], start=3):
        t = line.strip()
        if not t or t.startswith("#"):
            continue
        parts = t.split(",")
        try:
            rows.append((float(parts[c_dist]), float(parts[c_x]), float(parts[c_z]), float(parts[c_y])))
        except (ValueError, IndexError) as exc:
            raise UsageError(f"{path}:{n}: cannot parse {t!r}") from exc
    if len(rows) < 4:
        raise UsageError(f"{path}: fewer than 4 points")
    return np.asarray(rows)


def _longest_nondecreasing(values: np.ndarray) -> np.ndarray:
    """Mask of a longest non-decreasing subsequence (O(n log n), patience sorting).

    The fewest rows to drop so ``dist`` never steps back: one row that jumps ahead costs only
    itself, where "drop while below the running maximum" would drop every row after it (and a
    limit truncated that way closed with a chord across the circuit)."""
    import bisect

    tails: list[float] = []
    tail_idx: list[int] = []
    prev = np.full(len(values), -1)
    for i, x in enumerate(values):
        k = bisect.bisect_right(tails, x)
        if k == len(tails):
            tails.append(x)
            tail_idx.append(i)
        else:
            tails[k], tail_idx[k] = x, i
        prev[i] = tail_idx[k - 1] if k else -1
    keep = np.zeros(len(values), dtype=bool)
    i = tail_idx[-1] if tail_idx else -1
    while i >= 0:
        keep[i] = True
        i = prev[i]
    return keep


def spike_deviation(p: np.ndarray) -> np.ndarray:
    """Per point of a closed polyline, its distance from the Catmull–Rom segment through its
    neighbours (tangents from the next ones): a point that jumped off the line stands out by the
    jump (real recordings: ≤ 1.3 m), where a legit corner does not, however sparse the points."""
    n = len(p)
    i = np.arange(n)
    p0, p1, p2, p3 = p[(i - 2) % n], p[(i - 1) % n], p[(i + 1) % n], p[(i + 2) % n]
    t = np.linspace(0.0, 1.0, 33)[:, None, None]
    m1, m2 = (p2 - p0) / 2, (p3 - p1) / 2
    curve = (
        (2 * t**3 - 3 * t**2 + 1) * p1 + (t**3 - 2 * t**2 + t) * m1 + (-2 * t**3 + 3 * t**2) * p2 + (t**3 - t**2) * m2
    )
    return np.min(np.hypot(curve[..., 0] - p[None, :, 0], curve[..., 1] - p[None, :, 1]), axis=0)


SPIKE_M = 3.0  # a recorded point this far off its neighbours' curve is a glitch


def clean_trackfile_rows(rows: np.ndarray) -> np.ndarray:
    """Drop the recordings' glitches: the fewest rows so that ``dist`` never steps back
    (re-recorded stretches, a row whose dist jumps ahead), repeated positions, and points that
    jump off the line (``spike_deviation`` > ``SPIKE_M``) or turn back, worst first."""
    r = rows[_longest_nondecreasing(rows[:, 0])]
    step = np.hypot(*np.diff(r[:, 1:3], axis=0).T)
    r = r[np.concatenate([[True], step > 1e-3])]
    for _ in range(3):  # isolated spikes; a longer stray block is left to the width repair
        if len(r) < 5:
            break
        # Badness > 1: off the neighbours' curve by more than SPIKE_M, or a turn of more than 60°
        # between consecutive segments (a re-recorded stretch that steps back and forth).
        p = r[:, 1:3]
        seg = np.roll(p, -1, axis=0) - p
        prev = np.roll(seg, 1, axis=0)
        cos = np.sum(seg * prev, axis=1) / np.maximum(np.hypot(*seg.T) * np.hypot(*prev.T), 1e-9)
        score = np.maximum(spike_deviation(p) / SPIKE_M, (1.0 - cos) / 0.5)
        n = len(score)
        idx = np.arange(n)
        local_max = np.all([score >= score[(idx + k) % n] for k in (-2, -1, 1, 2)], axis=0)
        bad = np.nonzero(local_max & (score > 1.0))[0]
        if not len(bad):
            break
        r = np.delete(r, bad, axis=0)
    return r


def _read_csv(path: Path, min_cols: int) -> np.ndarray:
    try:
        data = np.loadtxt(path, delimiter=",", comments="#", ndmin=2)
    except ValueError as exc:
        raise UsageError(f"{path}: not a numeric CSV ({exc})") from exc
    if data.shape[1] < min_cols or len(data) < 4:
        raise UsageError(f"{path}: expected ≥ 4 rows of ≥ {min_cols} columns, got {data.shape}")
    return data


def _widths_from_limits(centre: ClosedCurve, limit: ClosedCurve) -> tuple[np.ndarray, float]:
    """Lateral position of a limit curve, as a function of centre progress; and its mean sign."""
    s, lat, _ = centre.project(limit.xy)
    return periodic_interp(centre.s, s, lat, centre.length), float(np.mean(lat))


def _match_along(a: ClosedCurve, b: ClosedCurve) -> np.ndarray:
    """For each sample of limit ``a``, the arc length of the nearest point of limit ``b``, searched
    forward from the previous match so it cannot jump across a hairpin to the wrong part of ``b``."""
    n = len(b)
    out = np.empty(len(a))
    j = int(b.project(a.xy[:1])[2][0])
    steps = np.arange(-4, 12)
    for i, p in enumerate(a.xy):
        win = (j + steps) % n
        d = np.sum((b.xy[win] - p) ** 2, axis=1)
        j = int(win[int(np.argmin(d))])
        out[i] = b.s[j] + float((p - b.xy[j]) @ b.tangent[j])
    # Never backwards along b (a wiggle in the matching would put a kink in the centre line).
    unwrapped = out[0] + np.concatenate([[0.0], np.cumsum((np.diff(out) + b.length / 2) % b.length - b.length / 2)])
    return np.mod(np.maximum.accumulate(unwrapped), b.length)


WIDTH_RANGE_M = (1.0, 40.0)  # a built half-width outside this is a broken build, not a circuit
LENGTH_TOLERANCE = 0.01  # built length vs the recording's own last ``dist``


def first_self_crossing(xy: np.ndarray) -> int | None:
    """Index of a segment of the closed polyline ``xy`` that properly crosses another, or None.

    Only segments whose midpoints are closer than the longest segment can cross, so a KD-tree
    pair query keeps this linear in practice."""
    from scipy.spatial import cKDTree

    n = len(xy)
    a, b = xy, np.roll(xy, -1, axis=0)
    r = float(np.hypot(*(b - a).T).max()) * 1.01
    pairs = cKDTree(0.5 * (a + b)).query_pairs(r, output_type="ndarray")
    if not len(pairs):
        return None
    i, j = pairs.T
    gap = np.minimum((j - i) % n, (i - j) % n)
    i, j = i[gap > 1], j[gap > 1]

    def orient(p: np.ndarray, q: np.ndarray, t: np.ndarray) -> np.ndarray:
        return np.sign((q - p)[:, 0] * (t - p)[:, 1] - (q - p)[:, 1] * (t - p)[:, 0])

    hit = (orient(a[i], b[i], a[j]) * orient(a[i], b[i], b[j]) < 0) & (
        orient(a[j], b[j], a[i]) * orient(a[j], b[j], b[i]) < 0
    )
    return int(i[hit][0]) if hit.any() else None


@dataclass
class _Build:
    centre: ClosedCurve
    left: np.ndarray  # signed, unclamped: < 0 where the limits cross
    right: np.ndarray
    a_is_left: bool


def _centre_and_widths(a: np.ndarray, b: np.ndarray) -> _Build:
    ca = ClosedCurve(a, ds=1.0, smoothing=0.0)
    cb = ClosedCurve(b, ds=1.0, smoothing=0.0)
    mid = 0.5 * (ca.xy + cb.point_at(_match_along(ca, cb)))  # halfway to the matching point of the other limit
    # The centre line is only the reference the limits are measured from (the widths come from the
    # limits themselves), so smooth it well: a kink would make its normals, hence the limits, jump.
    # Smooth over metres of the midline itself: the midpoints come one per metre of limit ``a``, and
    # where ``a`` is the inside of a hairpin (a third as long as the middle) a window of its samples
    # spans a wide arc and cut the centre line 2 m inside (11 m hairpin: 9 m radius, 7 / 3 m widths).
    mid = ClosedCurve(mid, ds=1.0, smoothing=0.0).xy
    mid = np.column_stack([_smooth_loop(mid[:, i], 5) for i in range(2)])
    centre = ClosedCurve(mid, ds=1.0, smoothing=0.0)
    la, sa = _widths_from_limits(centre, ca)
    lb, _ = _widths_from_limits(centre, cb)
    return _Build(centre, la, -lb, True) if sa > 0 else _Build(centre, lb, -la, False)


def _bad_stretches(bd: _Build) -> list[tuple[float, float]]:
    """Stretches (s0, length) where the width collapses or balloons against the surrounding
    ±150 m (the limits touch, cross, or one wanders off), grown by 15 m each side."""
    from scipy.ndimage import maximum_filter1d, median_filter

    c = bd.centre
    w = bd.left + bd.right
    ref = median_filter(w, size=2 * round(150.0 / c.ds) + 1, mode="wrap")
    bad = (w < 0.5 * ref) | (w > 1.8 * ref + 4.0) | (bd.left < WIDTH_RANGE_M[0]) | (bd.right < WIDTH_RANGE_M[0])
    if not bad.any():
        return []
    bad = maximum_filter1d(bad.astype(np.uint8), size=2 * round(15.0 / c.ds) + 1, mode="wrap").astype(bool)
    if bad.all():
        return [(0.0, c.length)]
    n = len(bad)
    first = int(np.argmin(bad))  # start scanning at a good sample so no run wraps
    out, i = [], 0
    while i < n:
        k = (first + i) % n
        if bad[k]:
            j = i
            while j < n and bad[(first + j) % n]:
                j += 1
            out.append((float(c.s[k]), (j - i) * c.ds))
            i = j
        else:
            i += 1
    return out


def _stretch_deviation(pts: np.ndarray, s_pts: np.ndarray, lat: np.ndarray, s0: float, span: float, length: float):
    """How far a limit's points inside a stretch stray sideways (against a reference line) from
    what its points just before and after it say (interpolated across); and the in-stretch mask."""
    rel = np.mod(s_pts - s0, length)
    inside = rel < span
    before = (rel > length - 40.0) & ~inside
    after = (rel >= span) & (rel < span + 40.0)
    if not inside.any() or not before.any() or not after.any():
        return 0.0, inside
    lb, la = float(np.median(lat[before])), float(np.median(lat[after]))
    expected = lb + (la - lb) * rel[inside] / max(span, 1e-6)
    return float(np.max(np.abs(lat[inside] - expected))), inside


def _jump_rate(s_pts: np.ndarray, lat: np.ndarray, inside: np.ndarray, length: float) -> float:
    """Largest sideways step per metre of progress between consecutive points of a limit in (and
    just around) a stretch."""
    idx = np.nonzero(inside)[0]
    if len(idx) < 1:
        return 0.0
    n = len(lat)
    k = np.unique(np.concatenate([idx - 1, idx, idx + 1]) % n)
    k = k[np.isin((k + 1) % n, k)]
    ds = np.abs((s_pts[(k + 1) % n] - s_pts[k] + length / 2) % length - length / 2)
    return float(np.max(np.abs(lat[(k + 1) % n] - lat[k]) / np.maximum(ds, 1.0), initial=0.0))


def _which_strays(
    dev: list[tuple[float, np.ndarray]], proj: list[tuple[np.ndarray, np.ndarray]], length: float, racing_line: bool
) -> list[bool] | None:
    """Which of the two limits went wrong in a stretch where they touch or cross (None: neither).

    In order of the evidence's strength: the one on the wrong side of the racing line by more than
    the line's kerb riding (≤ 2.3 m); the one that jumps sideways at the stretch's ends (a true
    limit moves smoothly against the reference line, even through a chicane); the one that strays
    further from its neighbours' lateral positions — both when that is a tie."""
    worst = max(dev[0][0], dev[1][0])
    if worst < 2.0:
        return None
    if racing_line:
        wrong = [
            float(np.max(-np.sign(np.median(lat)) * lat[dev[k][1]], initial=0.0)) for k, (_, lat) in enumerate(proj)
        ]
        if max(wrong) > 3.0 and min(wrong) < 0.4 * max(wrong):
            return [wrong[k] == max(wrong) for k in (0, 1)]
    jump = [_jump_rate(sp, lat, dev[k][1], length) for k, (sp, lat) in enumerate(proj)]
    if max(jump) > 1.0 and min(jump) < 0.35 * max(jump):
        return [jump[k] == max(jump) for k in (0, 1)]
    return [dev[k][0] >= 0.75 * worst for k in (0, 1)]


def _rebuilt_from_other(
    bd: _Build, rows: np.ndarray, inside: np.ndarray, other: np.ndarray, s0: float, span: float, left: bool
) -> np.ndarray | None:
    """``rows`` (one limit) with its rows inside a stretch replaced by the other limit offset by the
    track width interpolated across the stretch: where a limit jumped onto or across the other,
    the other's shape is the best witness of the corner (a spline bridge would cut it). None if
    the stretch's rows are not one block of the file."""
    idx = np.nonzero(inside)[0]
    if not len(idx) or np.any(np.diff(idx) != 1) or idx[0] == 0 or idx[-1] == len(rows) - 1:
        return None
    c = bd.centre
    w = bd.left + bd.right
    w0 = float(w[c.index(s0 - 3.0)])
    w1 = float(w[c.index(s0 + span + 3.0)])
    cb = ClosedCurve(other[:, 1:3], ds=2.0, smoothing=0.0)
    rel = np.mod(c.project(cb.xy)[0] - s0, c.length)
    sel = np.nonzero(rel < span)[0]
    sel = sel[np.argsort(rel[sel])]
    if len(sel) < 2:
        return None
    width = w0 + (w1 - w0) * rel[sel] / max(span, 1e-6)
    xy = cb.xy[sel] + cb.normal[sel] * (width if left else -width)[:, None]
    # Only points that go forward, clear of the rows kept on either side (a step back at a joint
    # would put a loop in the limit's spline).
    before, after = rows[idx[0] - 1], rows[idx[-1] + 1]
    r_new = np.mod(c.project(xy)[0] - s0, c.length)
    r_before, r_after = (
        float(np.mod(c.project(x[None, 1:3])[0][0] - s0 + c.length / 2, c.length) - c.length / 2)
        for x in (before, after)
    )
    ok = (r_new > r_before + 1.5) & (r_new < r_after - 1.5) & (r_new >= np.maximum.accumulate(r_new))
    xy = xy[ok]
    if len(xy) < 2:
        return None
    f = np.arange(1, len(xy) + 1) / (len(xy) + 1)  # dist and height: straight across the block
    synth = np.column_stack([before[0] + (after[0] - before[0]) * f, xy, before[3] + (after[3] - before[3]) * f])
    return np.vstack([rows[: idx[0]], synth, rows[idx[-1] + 1 :]])


def _build_from_limits(
    paths: tuple[Path, Path], a: np.ndarray, b: np.ndarray, raceline: np.ndarray | None
) -> tuple[_Build, np.ndarray, np.ndarray]:
    """Centre line and widths from the two limits, repairing stretches where they touch or cross.

    The limit that went wrong there (``_which_strays``; sideways positions against the racing line
    file, else the centre) is rebuilt from the other limit; when both stray alike, both lose those
    points and their splines bridge the gap. Returns the build and the (repaired) limits; the
    caller checks the result."""
    ref_line = ClosedCurve(raceline, ds=1.0, smoothing=0.0) if raceline is not None else None
    for _ in range(8):
        bd = _centre_and_widths(a[:, 1:3], b[:, 1:3])
        stretches = _bad_stretches(bd)
        if not stretches or stretches[0][1] >= bd.centre.length:
            break
        ref = ref_line or bd.centre
        proj = [(bd.centre.project(x[:, 1:3])[0], ref.project(x[:, 1:3])[1]) for x in (a, b)]
        changed = False
        for s0, span in stretches:  # one repair per round, then rebuild and look again
            dev = [
                _stretch_deviation(x[:, 1:3], sp, lat, s0, span, bd.centre.length)
                for x, (sp, lat) in zip((a, b), proj, strict=True)
            ]
            strays = _which_strays(dev, proj, bd.centre.length, ref_line is not None)
            if strays is None:
                continue  # neither limit strays: nothing to repair here (the checks will say)
            if strays[0] != strays[1]:
                k = 0 if strays[0] else 1
                rows, other = (a, b) if k == 0 else (b, a)
                left = bd.a_is_left == (k == 0)
                fixed = _rebuilt_from_other(bd, rows, dev[k][1], other, s0, span, left)
                if fixed is not None:
                    a, b = (fixed, b) if k == 0 else (a, fixed)
                    changed = True
                    break
            a = a[~dev[0][1]] if strays[0] else a
            b = b[~dev[1][1]] if strays[1] else b
            changed = True
            break
        if not changed:
            break
        for x, p in ((a, paths[0]), (b, paths[1])):
            if len(x) < 4:
                raise UsageError(f"{p}: too few points left after dropping where the limits touch or cross")
    return bd, a, b


def _check_build(
    paths: tuple[Path, Path], bd: _Build, last_dist: tuple[float, float], a: np.ndarray, b: np.ndarray
) -> None:
    """Refuse (one line: the file and the problem) a build that is not a plausible circuit."""
    c = bd.centre
    # the file furthest off first: that is the one to name (a truncated limit also bends the build)
    for p, d in sorted(zip(paths, last_dist, strict=True), key=lambda pd: -abs(c.length - pd[1])):
        if abs(c.length - d) > LENGTH_TOLERANCE * d:
            raise UsageError(
                f"{p}: the circuit built is {c.length:.0f} m long but the file's last dist is {d:.0f} m "
                f"(more than {LENGTH_TOLERANCE:.0%} apart: a truncated or scrambled recording?)"
            )
    for x, p in ((a, paths[0]), (b, paths[1])):
        k = first_self_crossing(ClosedCurve(x[:, 1:3], ds=1.0).xy)
        if k is not None:
            cx, cz = ClosedCurve(x[:, 1:3], ds=1.0).xy[k]
            raise UsageError(f"{p}: the limit crosses itself at x={cx:.0f}, z={cz:.0f} m")
    k = first_self_crossing(c.xy)
    if k is not None:
        x, z = c.xy[k]
        raise UsageError(f"{paths[0]}, {paths[1]}: the centre line crosses itself at x={x:.0f}, z={z:.0f} m")
    lo, hi = WIDTH_RANGE_M
    for w, side in ((bd.left, "left"), (bd.right, "right")):
        bad = (w < lo) | (w > hi)
        if bad.any():
            i = int(np.argmax(bad))
            p = paths[0] if (side == "left") == bd.a_is_left else paths[1]
            raise UsageError(
                f"{p}: the {side} half-width is {w[i]:.1f} m at lap distance {c.s[i]:.0f} m "
                f"(allowed {lo:g}–{hi:g} m: the limits touch, cross or wander off there)"
            )


def _from_limits(
    name: str, source: str, paths: tuple[Path, Path], a: np.ndarray, b: np.ndarray, raceline: np.ndarray | None
) -> Track:
    last_dist = (float(a[-1, 0]), float(b[-1, 0]))
    bd, a, b = _build_from_limits(paths, a, b, raceline)
    _check_build(paths, bd, last_dist, a, b)
    centre = bd.centre
    ha = periodic_interp(centre.s, centre.project(a[:, 1:3])[0], a[:, 3], centre.length)
    hb = periodic_interp(centre.s, centre.project(b[:, 1:3])[0], b[:, 3], centre.length)
    w_left, w_right = bd.left, bd.right
    if raceline is not None:
        rl, shift = line_from_points(centre, raceline, w_left, w_right, RACELINE_MARGIN)
        rsrc = f"file (pushed inside by up to {shift:.2f} m)" if shift else "file"
    else:
        rl, rsrc = min_curvature_line(centre, w_left, w_right, RACELINE_MARGIN), "computed"
    return Track(name, source, centre, w_left, w_right, rl, 0.5 * (ha + hb), rsrc)


def _clean(path: Path) -> np.ndarray:
    rows = clean_trackfile_rows(read_trackfile(path))
    if len(rows) < 4:
        raise UsageError(f"{path}: fewer than 4 usable points after dropping glitches")
    return rows


def load_trackfiles(prefix: str | Path) -> Track:
    """A circuit from the game's trackfiles (see the module docstring); glitches in the recordings
    are dropped or repaired, and a set that still does not build a plausible circuit is refused
    with a ``UsageError`` naming the file and the problem."""
    prefix = str(prefix)
    inner, outer = Path(prefix + "_innerlimit.track"), Path(prefix + "_outerlimit.track")
    for p in (inner, outer):
        if not p.is_file():
            raise UsageError(f"trackfile {p} not found (a trackfile prefix needs _innerlimit/_outerlimit.track)")
    rl_path = Path(prefix + "_racingline.track")
    rl = _clean(rl_path)[:, 1:3] if rl_path.is_file() else None
    a, b = _clean(inner), _clean(outer)
    try:
        return _from_limits(Path(prefix).name, prefix, (inner, outer), a, b, rl)
    except ValueError as exc:  # a degenerate curve
        raise UsageError(f"{inner}, {outer}: cannot build a circuit ({exc})") from exc


def load_tumftm(path: str | Path, raceline: str | Path | None = None) -> Track:
    path = Path(path)
    if not path.is_file():
        raise UsageError(f"TUMFTM track {path} not found")
    data = _read_csv(path, 4)
    centre = ClosedCurve(data[:, :2], ds=1.0, smoothing=0.0)  # the widths are relative to these very points
    s_in = centre.project(data[:, :2])[0]
    w_right = periodic_interp(centre.s, s_in, data[:, 2], centre.length)
    w_left = periodic_interp(centre.s, s_in, data[:, 3], centre.length)
    if raceline is None:
        guess = path.with_name(path.name.replace("_track.csv", "_raceline.csv"))
        raceline = guess if guess != path and guess.is_file() else None
    if raceline is not None:
        rl, shift = line_from_points(centre, _read_csv(Path(raceline), 2)[:, :2], w_left, w_right, RACELINE_MARGIN)
        rsrc = f"file (pushed inside by up to {shift:.2f} m)" if shift else "file"
    else:
        rl, rsrc = min_curvature_line(centre, w_left, w_right, RACELINE_MARGIN), "computed"
    name = path.stem.removesuffix("_track")
    return Track(name, str(path), centre, w_left, w_right, rl, None, rsrc)  # type: ignore[arg-type]


@functools.lru_cache(maxsize=4)
def _builtin() -> Track:
    centre = ClosedCurve(_RING_POINTS, ds=1.0, smoothing=3.0)
    n = len(centre)
    w = np.full(n, _RING_HALF_WIDTH)
    rl = min_curvature_line(centre, w, w, RACELINE_MARGIN)
    return Track("deepracing-ring", "builtin", centre, w, w.copy(), rl, None, "computed")  # type: ignore[arg-type]


def _procedural(seed: int) -> Track:
    from simulator.procedural import procedural_centre

    centre, w_left, w_right = procedural_centre(seed)
    rl = min_curvature_line(centre, w_left, w_right, RACELINE_MARGIN)
    return Track(f"procedural-{seed}", f"procedural:{seed}", centre, w_left, w_right, rl, None, "computed")  # type: ignore[arg-type]


@functools.lru_cache(maxsize=8)
def _load_cached(spec: str) -> Track:
    if spec.lower() in BUILTIN_TRACKS:
        return _builtin()
    from simulator.procedural import parse_seed

    seed = parse_seed(spec)
    if seed is not None:
        return _procedural(seed)
    p = Path(spec)
    if p.suffix.lower() == ".csv":
        return load_tumftm(p)
    if Path(spec + "_innerlimit.track").is_file() or Path(spec + "_outerlimit.track").is_file():
        return load_trackfiles(spec)
    if p.suffix == ".track":
        for suffix in ("_innerlimit", "_outerlimit", "_racingline"):
            if p.stem.endswith(suffix):
                return load_trackfiles(str(p.with_name(p.stem.removesuffix(suffix))))
    raise UsageError(
        f"unknown track {spec!r}: give a built-in name ({', '.join(BUILTIN_TRACKS)}), procedural:SEED, a TUMFTM CSV "
        f"(x_m,y_m,w_tr_right_m,w_tr_left_m) or a trackfile prefix (PREFIX_innerlimit.track must exist)"
    )


def load_track(spec: str | Path) -> Track:
    """Load a track from a built-in name, a TUMFTM CSV path or a trackfile prefix (cached)."""
    return _load_cached(str(spec))
