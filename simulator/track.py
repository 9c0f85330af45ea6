"""Race tracks: the game's trackfiles, the TUMFTM format and the project's built-in circuit.

Coordinates are the game's ground plane ``(x, z)`` in metres (``y`` is height, up). A track is a
centre line (a closed curve whose arc length is the lap distance, s = 0 on the start line, in the
driving direction) with left/right widths per sample, the two limit polylines, and a racing line.

``load_track(spec)`` takes:
  * a built-in name (``builtin``, ``default``; see ``BUILTIN_TRACKS``);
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
    for it in range(4):  # push, smooth, check again (the smoothing may give back a few cm)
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
        # (plus 5 cm so the smoothing does not take it back).
        shift = np.where(shift > 0, shift + 0.05, np.where(shift < 0, shift - 0.05, 0.0))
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


def clean_trackfile_rows(rows: np.ndarray) -> np.ndarray:
    """Drop the recordings' glitches: rows whose ``dist`` does not increase (re-recorded stretches)
    and single-point spikes (a turn of more than 60° between consecutive segments)."""
    keep = rows[:, 0] > np.maximum.accumulate(np.concatenate([[-np.inf], rows[:-1, 0]]))
    r = rows[keep]
    for _ in range(5):
        seg = np.diff(r[:, 1:3], axis=0)
        length = np.hypot(*seg.T)
        cosang = np.sum(seg[1:] * seg[:-1], axis=1) / np.maximum(length[1:] * length[:-1], 1e-9)
        spikes = np.nonzero(cosang < 0.5)[0] + 1
        if not len(spikes):
            break
        r = np.delete(r, spikes[::2], axis=0)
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


def _from_limits(name: str, source: str, a: np.ndarray, b: np.ndarray, raceline: np.ndarray | None) -> Track:
    ca = ClosedCurve(a[:, 1:3], ds=1.0, smoothing=0.0)
    cb = ClosedCurve(b[:, 1:3], ds=1.0, smoothing=0.0)
    mid = 0.5 * (ca.xy + cb.point_at(_match_along(ca, cb)))  # halfway to the matching point of the other limit
    # The centre line is only the reference the limits are measured from (the widths come from the
    # limits themselves), so smooth it well: a kink would make its normals, hence the limits, jump.
    mid = np.column_stack([_smooth_loop(mid[:, i], 5) for i in range(2)])
    centre = ClosedCurve(mid, ds=1.0, smoothing=0.0)
    la, sa = _widths_from_limits(centre, ca)
    lb, _ = _widths_from_limits(centre, cb)
    left, right = (la, -lb) if sa > 0 else (lb, -la)
    ha = periodic_interp(centre.s, centre.project(a[:, 1:3])[0], a[:, 3], centre.length)
    hb = periodic_interp(centre.s, centre.project(b[:, 1:3])[0], b[:, 3], centre.length)
    w_left, w_right = np.maximum(left, 0.5), np.maximum(right, 0.5)
    if raceline is not None:
        rl, shift = line_from_points(centre, raceline, w_left, w_right, RACELINE_MARGIN)
        rsrc = f"file (pushed inside by up to {shift:.2f} m)" if shift else "file"
    else:
        rl, rsrc = min_curvature_line(centre, w_left, w_right, RACELINE_MARGIN), "computed"
    return Track(name, source, centre, w_left, w_right, rl, 0.5 * (ha + hb), rsrc)


def load_trackfiles(prefix: str | Path) -> Track:
    prefix = str(prefix)
    inner, outer = Path(prefix + "_innerlimit.track"), Path(prefix + "_outerlimit.track")
    for p in (inner, outer):
        if not p.is_file():
            raise UsageError(f"trackfile {p} not found (a trackfile prefix needs _innerlimit/_outerlimit.track)")
    rl_path = Path(prefix + "_racingline.track")
    rl = clean_trackfile_rows(read_trackfile(rl_path))[:, 1:3] if rl_path.is_file() else None
    a, b = (clean_trackfile_rows(read_trackfile(p)) for p in (inner, outer))
    return _from_limits(Path(prefix).name, prefix, a, b, rl)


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


@functools.lru_cache(maxsize=8)
def _load_cached(spec: str) -> Track:
    if spec.lower() in BUILTIN_TRACKS:
        return _builtin()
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
        f"unknown track {spec!r}: give a built-in name ({', '.join(BUILTIN_TRACKS)}), a TUMFTM CSV "
        f"(x_m,y_m,w_tr_right_m,w_tr_left_m) or a trackfile prefix (PREFIX_innerlimit.track must exist)"
    )


def load_track(spec: str | Path) -> Track:
    """Load a track from a built-in name, a TUMFTM CSV path or a trackfile prefix (cached)."""
    return _load_cached(str(spec))
