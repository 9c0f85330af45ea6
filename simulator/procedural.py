"""Procedural circuits: a new closed track from every seed (``load_track("procedural:SEED")``).

One circuit teaches a model one circuit's scenery; the real trackfiles are only four. A seeded
generator gives as many circuits as training wants, each with straights, hairpins, medium and fast
corners turning both ways, like the real ones, while the trackfiles stay held out for evaluation.

The shape is a star polygon (vertices at sorted angles, random radii, so it never crosses itself)
whose corners are filleted with arcs of random radius; a smoothing spline then makes the curvature
continuous. A candidate is redrawn until it is a plausible circuit: its length in range, no corner
tighter than ``MIN_RADIUS_M``, and no two parts of the lap closer than their barriers allow.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from protocol.errors import UsageError
from simulator.geometry import ClosedCurve

PREFIX = "procedural:"
LENGTH_RANGE_M = (2500.0, 6000.0)
MIN_RADIUS_M = 12.0
HALF_WIDTH_RANGE_M = (5.0, 8.5)
# Barriers stand 11 m beyond each limit (simulator.render); keep a margin between two parts of the lap.
CLEARANCE_M = 2 * 11.0 + 12.0
_MAX_TURN = np.radians(155.0)
_ATTEMPTS = 400


class ProceduralTrackError(UsageError):
    """No valid circuit came out of a seed (each of the 200 seeds tried gave one)."""


def parse_seed(spec: str) -> int | None:
    """The seed of a ``procedural:SEED`` spec, None for other specs; a bad seed is a UsageError."""
    if not spec.lower().startswith(PREFIX):
        return None
    text = spec[len(PREFIX) :]
    if not (text.isascii() and text.isdigit()):
        raise UsageError(f"bad track {spec!r}: procedural circuits are named procedural:SEED, SEED a whole number ≥ 0")
    return int(text)


def _corner_radius(rng: np.random.Generator) -> float:
    """Hairpins (30 %), medium corners (45 %) and fast ones (25 %)."""
    kind = rng.choice(3, p=[0.3, 0.45, 0.25])
    lo, hi = [(14.0, 30.0), (30.0, 90.0), (90.0, 260.0)][kind]
    return float(rng.uniform(lo, hi))


def _polygon(rng: np.random.Generator) -> np.ndarray:
    n = int(rng.integers(8, 15))
    gaps = rng.uniform(0.5, 1.5, n)
    angles = np.cumsum(gaps) / gaps.sum() * 2 * np.pi + rng.uniform(0, 2 * np.pi)
    base = rng.uniform(380.0, 800.0)
    radii = base * rng.uniform(0.3, 1.0, n)
    return np.column_stack([radii * np.cos(angles), radii * np.sin(angles)])


def _filleted(poly: np.ndarray, rng: np.random.Generator) -> np.ndarray | None:
    """Straights joined by circular arcs, sampled every few metres; None if a turn is too sharp."""
    d_out = np.roll(poly, -1, axis=0) - poly  # edge i runs from vertex i to vertex i+1
    edge = np.hypot(*d_out.T)
    u_out = d_out / edge[:, None]
    u_in = np.roll(u_out, 1, axis=0)
    cross = u_in[:, 0] * u_out[:, 1] - u_in[:, 1] * u_out[:, 0]
    turn = np.arctan2(cross, np.einsum("ij,ij->i", u_in, u_out))
    if np.any(np.abs(turn) > _MAX_TURN):
        return None
    half = np.maximum(np.abs(turn) / 2, 1e-6)
    radius = np.array([_corner_radius(rng) for _ in poly])
    room = 0.45 * np.minimum(edge, np.roll(edge, 1))  # each corner may use under half of either straight
    tangent = np.minimum(radius * np.tan(half), room)
    radius = tangent / np.tan(half)  # a corner that does not fit its straights is tightened
    pts: list[np.ndarray] = []
    for i in range(len(poly)):
        side = 1.0 if turn[i] >= 0 else -1.0
        a = poly[i] - u_in[i] * tangent[i]
        centre = a + side * radius[i] * np.array([-u_in[i, 1], u_in[i, 0]])
        start = np.arctan2(a[1] - centre[1], a[0] - centre[0])
        steps = max(3, int(abs(turn[i]) * radius[i] / 2.0))
        phi = start + side * np.linspace(0.0, abs(turn[i]), steps)
        pts.append(centre + radius[i] * np.column_stack([np.cos(phi), np.sin(phi)]))
        b = poly[i] + u_out[i] * tangent[i]
        nxt = poly[(i + 1) % len(poly)] - u_out[i] * tangent[(i + 1) % len(poly)]
        k = max(2, int(np.linalg.norm(nxt - b) / 10.0))
        pts.append(b + np.outer(np.linspace(0.0, 1.0, k, endpoint=False)[1:], nxt - b))
    return np.vstack(pts)


def _clear_of_itself(curve: ClosedCurve, half_width: np.ndarray) -> bool:
    """No two parts of the lap nearer than their limits plus barriers plus a margin."""
    reach = float(2 * half_width.max() + CLEARANCE_M)
    pairs = cKDTree(curve.xy).query_pairs(reach, output_type="ndarray")
    if not len(pairs):
        return True
    gap = np.abs(curve.s[pairs[:, 0]] - curve.s[pairs[:, 1]])
    gap = np.minimum(gap, curve.length - gap)
    return bool(np.all(gap < 3 * reach))  # only neighbours along the lap may be that close


def procedural_centre(seed: int) -> tuple[ClosedCurve, np.ndarray, np.ndarray]:
    """The centre line and the left and right half-widths of circuit ``seed``."""
    rng = np.random.default_rng([seed, 20261218])
    for _ in range(_ATTEMPTS):
        pts = _filleted(_polygon(rng), rng)
        if pts is None:
            continue
        curve = ClosedCurve(pts, ds=1.0, smoothing=0.5)
        if not LENGTH_RANGE_M[0] <= curve.length <= LENGTH_RANGE_M[1]:
            continue
        if np.abs(curve.curvature).max() > 1.0 / MIN_RADIUS_M:
            continue
        w0 = rng.uniform(*HALF_WIDTH_RANGE_M)
        phase = rng.uniform(0, 2 * np.pi, 2)
        wave = 2 * np.pi * curve.s / curve.length * int(rng.integers(2, 6))
        w_left = np.clip(w0 + 0.8 * np.sin(wave + phase[0]), *HALF_WIDTH_RANGE_M)
        w_right = np.clip(w0 + 0.8 * np.sin(wave + phase[1]), *HALF_WIDTH_RANGE_M)
        if not _clear_of_itself(curve, np.maximum(w_left, w_right)):
            continue
        return curve, w_left, w_right
    raise ProceduralTrackError(f"procedural:{seed}: no valid circuit in {_ATTEMPTS} draws; try another seed")


def map_sheet(out: Path, seeds: list[int], cols: int = 4) -> Path:
    """A PNG grid of the circuits' maps (limits, start line), each titled with its seed and length."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = -(-len(seeds) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.2 * rows), squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    for ax, seed in zip(axes.flat, seeds, strict=False):  # more axes than seeds in the last row
        centre, w_left, w_right = procedural_centre(seed)
        for lat in (w_left, -w_right):
            ax.plot(*centre.offset(lat).T, color="0.15", lw=0.7)
        ax.plot(*centre.xy[0], "o", color="tab:red", ms=4)
        k = np.abs(centre.curvature).max()
        ax.set_title(f"procedural:{seed}, {centre.length / 1000:.2f} km, tightest {1 / k:.0f} m", fontsize=8)
        ax.set_aspect("equal")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m simulator.procedural", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("sheet", help="write a PNG of the circuits' maps")
    p.add_argument("out", type=Path, help="PNG file to write")
    p.add_argument("--seeds", type=int, nargs="+", default=list(range(12)), help="circuit seeds (default 0..11)")
    p.add_argument("--cols", type=int, default=4, help="maps per row (default 4)")
    args = ap.parse_args(argv)
    if args.cols < 1 or any(s < 0 for s in args.seeds):
        print("--cols must be ≥ 1 and every seed ≥ 0", file=sys.stderr)
        return 2
    print(map_sheet(args.out, args.seeds, args.cols))
    return 0


if __name__ == "__main__":
    sys.exit(main())
