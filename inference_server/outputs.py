"""Turn a model's raw output into what the wire carries: Bézier control points (+ a sampled trajectory).

* ``bezier`` models: their output *is* the control points.
* ``waypoints`` models: a least-squares Bézier fit (``protocol.bezier.fit``, uniform t over the
  horizon, degree ``bezier_order`` or 7) so the controller sees one curve format.
* ``controls`` models (end-to-end steering/throttle): no curve; they are served over HTTP only
  (the Zenoh controller path needs a curve).
"""

from __future__ import annotations

import numpy as np

from inference_server.models.base import ModelMetadata
from protocol import bezier

DEFAULT_FIT_ORDER = 7


def curve_order(meta: ModelMetadata) -> int | None:
    if meta.output == "controls":
        return None
    return int(meta.bezier_order or DEFAULT_FIT_ORDER)


def control_points(meta: ModelMetadata, out: np.ndarray) -> np.ndarray | None:
    """(..., n+1, 2) control points for a batch of outputs, or None for a controls model."""
    if meta.output == "bezier":
        return np.asarray(out, dtype=np.float64)
    if meta.output == "waypoints":
        pts = np.asarray(out, dtype=np.float64)
        order = curve_order(meta)
        return bezier.fit(pts, order)
    return None


def trajectory(cp: np.ndarray, horizon_s: float, samples: int) -> list[tuple[float, float, float]]:
    """(t seconds, x, y) samples of the curve, uniform in the curve parameter (= uniform in time)."""
    pts = bezier.evaluate(cp, samples)
    ts = bezier.uniform_t(samples) * horizon_s
    return [(float(t), float(p[0]), float(p[1])) for t, p in zip(ts, pts, strict=True)]


def is_finite(out: np.ndarray) -> bool:
    return bool(np.isfinite(out).all())
