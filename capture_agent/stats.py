"""Cheap latency accounting: a preallocated ring of samples, percentiles on demand."""

from __future__ import annotations

import numpy as np


class LatencyStats:
    """Keep the last ``capacity`` samples (ns) and the count of all of them."""

    def __init__(self, capacity: int = 100_000):
        self._v = np.zeros(capacity, np.int64)
        self.count = 0

    def add(self, ns: int) -> None:
        self._v[self.count % self._v.size] = ns
        self.count += 1

    def values(self) -> np.ndarray:
        return self._v[: min(self.count, self._v.size)]

    def percentiles_ms(self, qs: tuple[float, ...] = (50, 90, 99, 99.9)) -> dict[str, float]:
        v = self.values()
        if v.size == 0:
            return {}
        out = {f"p{q:g}": float(x) / 1e6 for q, x in zip(qs, np.percentile(v, qs), strict=True)}
        out["max"] = float(v.max()) / 1e6
        return out
