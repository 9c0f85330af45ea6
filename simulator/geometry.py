"""Closed smooth plane curves: periodic splines resampled by arc length, with fast projection.

Points are 2D ``(x, z)`` in the game's ground plane (see ``simulator.track``). The game's world
frame is right-handed with y up, so seen from above with ``x`` to the right, ``z`` points DOWN
the page (checked against a real capture: the game's right vector is the forward vector turned
by +90° in (x, z) coordinates). Hence the car's left of a heading ``t = (t_x, t_z)`` is
``(t_z, -t_x)``, and a positive curvature (a left turn) turns the heading angle ``atan2(t_z, t_x)``
negatively.
"""

from __future__ import annotations

import numpy as np
from scipy.interpolate import splev, splprep
from scipy.spatial import cKDTree


def _dedupe(points: np.ndarray, min_step: float = 1e-3) -> np.ndarray:
    """Drop consecutive duplicates and a closing point equal to the first (loops close implicitly)."""
    p = np.asarray(points, dtype=float)
    keep = np.ones(len(p), dtype=bool)
    keep[1:] = np.hypot(*(p[1:] - p[:-1]).T) > min_step
    p = p[keep]
    while len(p) > 3 and np.hypot(*(p[-1] - p[0])) <= min_step:
        p = p[:-1]
    return p


class ClosedCurve:
    """A closed curve sampled every ``ds`` metres of arc length (first sample at s = 0)."""

    def __init__(self, points: np.ndarray, ds: float = 1.0, smoothing: float = 0.0):
        p = _dedupe(points)
        if len(p) < 4:
            raise ValueError(f"a closed curve needs at least 4 distinct points, got {len(p)}")
        # Periodic parametric spline through (or, with smoothing > 0, near) the points; the
        # smoothing factor is per point, squared metres, so it scales with the number of points.
        closed = np.vstack([p, p[:1]])
        u = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(closed, axis=0).T))])
        tck, _ = splprep([closed[:, 0], closed[:, 1]], u=u, s=smoothing * len(p), per=True, k=3)
        # Dense evaluation → arc length → uniform resampling.
        n_dense = max(4000, int(u[-1] / ds * 8))
        ud = np.linspace(0.0, u[-1], n_dense, endpoint=False)
        xd, zd = splev(ud, tck)
        seg = np.hypot(np.diff(np.append(xd, xd[0])), np.diff(np.append(zd, zd[0])))
        sd = np.concatenate([[0.0], np.cumsum(seg)])
        length = float(sd[-1])
        n = max(8, round(length / ds))
        self.length = length
        self.ds = length / n
        self.s = np.arange(n) * self.ds
        uu = np.interp(self.s, sd, np.append(ud, u[-1]))
        x, z = splev(uu, tck)
        dx, dz = splev(uu, tck, der=1)
        ddx, ddz = splev(uu, tck, der=2)
        self.xy = np.column_stack([x, z])
        speed = np.hypot(dx, dz)
        self.tangent = np.column_stack([dx, dz]) / speed[:, None]
        self.normal = np.column_stack([self.tangent[:, 1], -self.tangent[:, 0]])  # the driver's left
        self.curvature = -(dx * ddz - dz * ddx) / speed**3  # > 0 turning left
        self.heading = np.arctan2(self.tangent[:, 1], self.tangent[:, 0])
        self._tree = cKDTree(self.xy)

    def __len__(self) -> int:
        return len(self.s)

    def wrap(self, s: np.ndarray | float) -> np.ndarray | float:
        return np.mod(s, self.length)

    def index(self, s: np.ndarray | float) -> np.ndarray | int:
        return np.mod(np.round(np.asarray(s) / self.ds).astype(int), len(self.s))

    def point_at(self, s: np.ndarray | float) -> np.ndarray:
        """Linear interpolation between samples (they are ~1 m apart on a smooth curve)."""
        s = np.mod(np.asarray(s, dtype=float), self.length)
        f = s / self.ds
        i0 = np.floor(f).astype(int) % len(self.s)
        i1 = (i0 + 1) % len(self.s)
        w = (f - np.floor(f))[..., None]
        return self.xy[i0] * (1.0 - w) + self.xy[i1] * w

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Nearest-point projection: (arc length s, signed lateral offset, +left; nearest sample index)."""
        pts = np.atleast_2d(np.asarray(points, dtype=float))
        _, idx = self._tree.query(pts)
        d = pts - self.xy[idx]
        along = np.einsum("ij,ij->i", d, self.tangent[idx])
        lat = np.einsum("ij,ij->i", d, self.normal[idx])
        s = np.mod(self.s[idx] + along, self.length)
        return s, lat, idx

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Unsigned distance from each point to the curve (refined between samples)."""
        _, lat, _ = self.project(points)
        return np.abs(lat)

    def offset(self, lateral: np.ndarray | float) -> np.ndarray:
        """The curve moved sideways by ``lateral`` metres (+left), per sample."""
        return self.xy + self.normal * np.broadcast_to(np.asarray(lateral, dtype=float), (len(self.s),))[:, None]


def periodic_interp(s_query: np.ndarray | float, s: np.ndarray, values: np.ndarray, period: float) -> np.ndarray:
    """np.interp on a loop of length ``period`` (``s`` need not be sorted)."""
    order = np.argsort(s)
    ss, vv = s[order], values[order]
    return np.interp(np.mod(s_query, period), ss, vv, period=period)
